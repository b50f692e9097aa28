"""The registry mirror logs a frame's transform only when it changed: a sim world republishes every body each
step, and re-logging an unchanged pose cost most of a robot simulation's recording time.  What a viewer sees
at any time (rerun's latest-at) is the same."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from surgapp_testplugin.rrd import read_rrd  # noqa: E402

from surgapp.frames import FrameRegistry  # noqa: E402
from surgapp.recording import Recorder  # noqa: E402
from surgapp.session.clock import SimClock  # noqa: E402


def _T(x):
    M = np.eye(4)
    M[:3, 3] = (x, 0.0, 0.0)
    return M


def test_an_unchanged_pose_is_not_logged_again_a_changed_one_is(tmp_path):
    frames = FrameRegistry(clock=SimClock())
    path = tmp_path / "r.rrd"
    rec = Recorder(path)
    rec.mirror(frames)
    for k, x in enumerate([0.1, 0.1, 0.1, 0.2, 0.2, 0.1]):
        frames.set("world", "body", _T(x), stamp=float(k))
    frames.set("world", "fixed", _T(0.3), static=True)
    frames.set("world", "fixed", _T(0.3), static=True)
    rec.close()
    rows = read_rrd(path)
    moved = [(r["time"], r["Transform3D:translation"][0][0]) for r in rows["/world/body"]
             if r.get("Transform3D:translation")]
    assert np.allclose(moved, [(0.0, 0.1), (3.0, 0.2), (5.0, 0.1)], atol=1e-6)
    assert len([r for r in rows["/world/fixed"] if r.get("Transform3D:translation")]) == 1
