"""Every sweep of a real arm shown and confirmed before it runs: batch mode needs allow_motion and confirms
nothing else; a refused sweep stops the run before the arm moves for it (checked on the arm's joints); the
request's ranges are the planned stops' (inside the safety limits); the GUI channel blocks until answered or
cancelled; the panel shows the ranges and its Confirm button answers."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import Cancelled, PluginError
from surgapp.frames import FrameRegistry
from surgapp.session.clock import SimClock
from surgapp.sim.world import SimWorld

from surgapp_dvrk_calib import confirm as C
from surgapp_dvrk_calib import step2_kinematics


def _request():
    return C.sweep_request("J1", [np.array([0.3, 0.0, 0.15]), np.array([-0.3, 0.0, 0.15])], np.zeros(3),
                           ["yaw", "pitch", "insertion"], ["revolute", "revolute", "prismatic"])


def test_request_names_each_moving_joint_with_its_range():
    r = _request()
    assert r.joints == ("yaw", "insertion") and r.stops == 2
    assert r.lower == pytest.approx((-0.3, 0.0)) and r.upper == pytest.approx((0.3, 0.15))
    assert r.rows() == [("yaw", "-17.2 deg", "17.2 deg"), ("insertion", "0.0 mm", "150.0 mm")]


def test_batch_mode_needs_allow_motion_and_confirms_nothing_else():
    with pytest.raises(PluginError, match="allow_motion = true"):
        C.BatchConfirmer(False)(_request())
    yes = C.BatchConfirmer(True)
    assert yes(_request()) and yes(_request()) and len(yes.confirmed) == 2


class _Ctx:
    def __init__(self, devices):
        self.devices = devices
        self.progress = type("P", (), {"total": lambda *a: None, "advance": lambda *a: None})()

    def device(self, role):
        return self.devices[role]

    def check_cancelled(self):
        pass


def test_a_refused_sweep_stops_before_the_arm_moves_for_it():
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"bodies": [], "renderer": "tiny"}, seed=0, frames=frames, clock=clock)
    env = DeviceEnv(frames=frames, clock=clock, seed=0, world_factory=lambda: world)
    psm = open_device("psm", "robot", {"backend": "sim-psm", "control_dt": 0.5}, env)
    tracker = open_device("tracker", "tracker", {"backend": "sim", "xyz": [0.9, -0.9, 0.9], "look_at": [0, 0, 0.1],
                                                  "tools": {"Mt": "psm_tip_marker", "Mp": "psm_base_marker"}}, env)
    stops = step2_kinematics.plan_sweeps(psm.joint_limits, arc_points=5, wrist_grid=3, random_poses=0)
    asked = []

    def operator(request):  # a fake confirmer: yes to J1, no to J2
        asked.append(request)
        return request.sweep == "J1"

    with world, psm, tracker:
        with pytest.raises(PluginError, match="sweep J2 .* not confirmed"):
            step2_kinematics.collect(_Ctx({"psm": psm, "tracker": tracker}), stops, confirm=operator)
        last_j1 = [s.q for s in stops if s.sweep == "J1"][-1]
        np.testing.assert_allclose(psm.joint_positions(), last_j1, atol=1e-9)  # nothing of J2 ran
    assert [r.sweep for r in asked] == ["J1", "J2"]
    j2 = np.array([s.q for s in stops if s.sweep == "J2"])
    r = asked[1]
    i = r.joints.index("psm_outer_pitch") if "psm_outer_pitch" in r.joints else None
    assert i is not None, r.joints
    assert r.lower[i] == pytest.approx(j2[:, 1].min()) and r.upper[i] == pytest.approx(j2[:, 1].max())
    lim = psm.joint_limits
    for name, lo, hi in zip(r.joints, r.lower, r.upper):
        k = psm.joint_names.index(name)
        assert lim[k, 0] <= lo <= hi <= lim[k, 1]


def test_channel_blocks_until_the_panel_answers_or_the_run_is_cancelled():
    ch = C.PanelChannel()
    got = []
    t = threading.Thread(target=lambda: got.append(ch.ask(_request())))
    t.start()
    for _ in range(100):
        if ch.pending is not None:
            break
        time.sleep(0.01)
    assert ch.pending is not None and ch.pending.sweep == "J1" and not got
    ch.answer(True)
    t.join(2)
    assert got == [True] and ch.pending is None
    with pytest.raises(Cancelled):
        ch.ask(_request(), cancelled=lambda: True, poll_s=0.01)


@pytest.mark.gui
def test_panel_shows_the_sweep_and_confirms_it(qtbot):
    from surgapp_dvrk_calib.panel import DvrkCalibPanel

    ch = C.PanelChannel()
    panel = DvrkCalibPanel(channel=ch)
    qtbot.addWidget(panel)
    assert ch.listening
    got = []
    t = threading.Thread(target=lambda: got.append(ch.ask(_request())))
    t.start()
    qtbot.waitUntil(lambda: ch.pending is not None, timeout=2000)
    panel.poll()
    assert panel.ranges.rowCount() == 2 and panel.ranges.item(1, 2).text() == "150.0 mm"
    assert not panel.confirm_button.isHidden()
    panel.confirm_button.click()
    t.join(2)
    assert got == [True]
    panel.poll()
    assert panel.confirm_button.isHidden()


class _Guard:
    def __init__(self, allow):
        self.requires_permission, self.allow_motion = True, allow


def test_confirmer_for_a_real_arm_batch_gui_and_sim():
    real_off, real_on = type("R", (), {"guard": _Guard(False)})(), type("R", (), {"guard": _Guard(True)})()
    sim = type("S", (), {"guard": type("G", (), {"requires_permission": False})()})()
    batch_ctx = type("Ctx", (), {"visuals": None, "cancelled": lambda self: False})()
    assert C.confirmer_for(batch_ctx, sim) is None
    with pytest.raises(PluginError, match="allow_motion = true"):
        C.confirmer_for(batch_ctx, real_off)  # before step 1: nothing could move anyway
    assert isinstance(C.confirmer_for(batch_ctx, real_on), C.BatchConfirmer)  # no panel listening
    gui_ctx = type("Ctx", (), {"visuals": object(), "cancelled": lambda self: False})()
    C.CHANNEL.attach()  # what the GUI's panel does
    try:
        ask = C.confirmer_for(gui_ctx, real_on)
    finally:
        C.CHANNEL.detach()
    assert not isinstance(ask, C.BatchConfirmer)
    got = []
    t = threading.Thread(target=lambda: got.append(ask(_request())))
    t.start()
    for _ in range(200):
        if C.CHANNEL.pending is not None:
            break
        time.sleep(0.01)
    C.CHANNEL.answer(False)  # the operator refuses
    t.join(2)
    assert got == [False]
