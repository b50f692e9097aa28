"""Every bad value of every sim camera / tracker / world parameter is a ConfigError naming the key.

Fuzz-style: for each parameter, ragged and nested lists, strings, NaN/inf, booleans, wrong lengths and
non-positive sizes.  The assertion is exact: a ConfigError (not numpy's ValueError/TypeError, not a
pybullet error) whose message contains the parameter's full dotted key.  A control test opens each
device with every parameter set to a good value, so the bad cases fail for the value, not the set-up.
"""

import math
import re

import pytest

from surgapp.session.clock import SimClock
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError
from surgapp.frames import FrameRegistry
from surgapp.sim.world import SimWorld

NAN, INF = math.nan, math.inf
K_GOOD = [[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]
K_SMALL = [[62.0, 0.0, 32.0], [0.0, 62.0, 24.0], [0.0, 0.0, 1.0]]  # a calibration of the 64x48 camera

BAD_VEC3 = [[1, 2], [1, 2, 3, 4], [], [[1, 2, 3]], [1, [2], 3], [[1, 2], [3]], "abc", "1 2 3", ["1", "2", "3"],
            [1, NAN, 3], [1, 2, INF], [True, False, True], 5, {"x": 1}]
BAD_POSITIVE = [0, -1, -0.5, NAN, INF, -INF, "1", [1], [[1]], True]
BAD_NONNEG = [-1e-3, -1, NAN, INF, "0", [0], False]
BAD_NUMBER = [NAN, INF, -INF, "1", [1], True]
BAD_NAME = ["", "  ", 5, ["world"], {"a": 1}]
BAD_BOOL = ["yes", "false", 1, 0, [True]]


def _cases(spec: dict) -> list:
    return [pytest.param(key, value, id=f"{key}={value!r}") for key, values in spec.items() for value in values]


def _session(bodies=None):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"bodies": bodies or []}, seed=0, frames=frames, clock=clock)
    return world, DeviceEnv(frames=frames, clock=clock, seed=0, world_factory=lambda: world)


def _expect_config_error(fn, key: str) -> None:
    """``fn()`` raises exactly a ConfigError whose message names ``key``."""
    with pytest.raises(Exception) as info:
        fn()
    assert type(info.value) is ConfigError, f"{type(info.value).__name__}: {info.value}"
    assert re.search(re.escape(key) + r"(?!\w)", str(info.value)), f"{key!r} not named in: {info.value}"


# ------------------------------------------------------------------------------------------- camera

CAMERA_BAD = {
    "width": [8, -640, 0, 640.5, NAN, "640", [640], True],
    "height": [8, -480, 480.5, INF, "480", [480]],
    "fx": BAD_POSITIVE, "fy": BAD_POSITIVE, "cx": BAD_NUMBER, "cy": BAD_NUMBER,
    "K": [[[600, 0, 320], [0, 600, 240]], [[600, 0, 320], [0, 600], [0, 0, 1]], [600, 0, 320, 0, 600, 240, 0, 0, 1],
          [[[600], 0, 320], [0, 600, 240], [0, 0, 1]], [["600", 0, 320], [0, 600, 240], [0, 0, 1]],
          [[NAN, 0, 320], [0, 600, 240], [0, 0, 1]], [[600, 0, INF], [0, 600, 240], [0, 0, 1]],
          [[-600, 0, 320], [0, 600, 240], [0, 0, 1]], [[600, 0, 320], [0, 600, 240], [0, 0, 2]], "K", [], 600,
          [[60, 0, -5000], [0, 60, 24], [0, 0, 1]]],
    "dist": [[0.1, 0.2, 0.3], [], [[0.1, 0.2, 0, 0, 0]], [[0.1], [0.2], 0, 0, 0], ["0.1", 0, 0, 0, 0],
             [NAN, 0, 0, 0, 0], [INF, 0, 0, 0], "none", 0.1, [1e308, 0, 0, 0, 0]],
    "mount": BAD_NAME, "frame": BAD_NAME,
    "xyz": BAD_VEC3, "rpy": BAD_VEC3, "look_at": BAD_VEC3 + [[0.0, -0.4, 0.3]],  # the last: looks at its own eye
    "fps": BAD_POSITIVE, "focus_distance": BAD_POSITIVE,
    "noise_sigma": BAD_NONNEG, "exposure": BAD_NONNEG, "exposure_jitter": BAD_NONNEG, "motion_blur": BAD_NONNEG,
    "depth_of_field": BAD_NONNEG, "defocus_sigma": BAD_NONNEG, "calibration_noise": BAD_NONNEG,
    "vignetting": [-0.1, 1.5, NAN, "0.5", [0.5]], "motion_blur_angle": BAD_NUMBER,
    "calibration_views": [0, 2, -15, 15.5, NAN, "15", [15], 10 ** 8],
    "calibration": ["simulate", "", 5, ["truth"], {"dist": [0, 0, 0, 0, 0]}, {"K": K_GOOD, "distortion": []},
                    {"K": [[600, 0, 320], [0, 600]]}, {"K": "K"}, {"K": K_GOOD, "dist": ["a", 0, 0, 0, 0]},
                    {"K": K_GOOD, "dist": [[0, 0], 0, 0, 0]}, {"K": K_GOOD},  # K_GOOD: cx far outside 64x48
                    {"K": K_SMALL, "dist": [1e308, 0, 0, 0, 0]}],
    "near": BAD_POSITIVE, "far": BAD_POSITIVE + [0.001],  # the last: not beyond near = 0.01
    "model": ["pinhol", "", 5, ["pinhole"]],
}
CAMERA_BASE = {"backend": "sim", "width": 64, "height": 48, "xyz": [0.0, -0.4, 0.3]}


@pytest.mark.parametrize("key, value", _cases(CAMERA_BAD))
def test_bad_camera_value_is_a_config_error_naming_the_key(key, value):
    params = {**CAMERA_BASE, key: value}
    if key == "far":
        params["near"] = 0.01
    world, env = _session()
    with world:
        _expect_config_error(lambda: open_device("cam", "camera", params, env), f"devices.cam.{key}")


def test_camera_opens_with_every_parameter_good():
    good = {**CAMERA_BASE, "fx": 60.0, "fy": 61, "cx": 31.5, "cy": 23.5, "dist": [-0.1, 0.01, 0, 0, 0],
            "mount": "world", "frame": "eye", "rpy": [-120, 0, 0], "fps": 15, "focus_distance": 0.4,
            "noise_sigma": 1, "exposure": 1.1, "exposure_jitter": 0.01, "motion_blur": 0, "depth_of_field": 0,
            "defocus_sigma": 0, "calibration_noise": 0.2, "vignetting": 0.2, "motion_blur_angle": 10,
            "calibration_views": 15, "calibration": {"K": K_SMALL, "dist": [0, 0, 0, 0]}, "near": 0.01, "far": 3,
            "model": "pinhole"}
    world, env = _session()
    with world, open_device("cam", "camera", good, env) as cam:
        assert cam.size == (64, 48) and cam.K_true[0, 0] == 60.0 and cam.K[0, 0] == 62.0
        assert cam.grab().image.shape == (48, 64, 3)
    world, env = _session()
    with world, open_device("cam", "camera", {**CAMERA_BASE, "K": K_SMALL, "look_at": [0, 0, 0]}, env) as cam:
        assert cam.K_true[0, 2] == 32.0


# ------------------------------------------------------------------------------------------ tracker

TOOL = {"name": "probe", "kind": "primitive", "shape": "sphere", "size": 0.02}
TRACKER_BASE = {"backend": "sim", "frame": "polaris", "xyz": [0.0, -1.5, 0.3], "tools": {"probe_m": "probe"}}
TRACKER_BAD = {
    "frame": BAD_NAME, "mount": BAD_NAME,
    "xyz": BAD_VEC3, "rpy": BAD_VEC3, "look_at": BAD_VEC3 + [[0.0, -1.5, 0.3]],
    "tools": [{}, [], "probe", 5, {"p": 5}, {"p": ""}, {"p": ["probe"]}, {"p": {"q": "probe"}}, ["probe", 5],
              [["probe"]], [""]],
    "rate": BAD_POSITIVE, "marker_radius": BAD_POSITIVE,
    "noise_rms": BAD_NONNEG, "orientation_noise_deg": BAD_NONNEG,
    "dropout": [-0.1, 1.0, 1.5, NAN, "0.1", [0.1], True],
    "occlusion": BAD_BOOL,
    "ignore": [[["panda"]], [5], "panda", [""], [["a", "b"], "c"], {"panda": 1}, [None]],
    "volume": ["pyramid", 5, [1, 2], {"kind": 5}, {"kind": "pyramid", "near": "a"}, {"kind": "pyramid", "near": [1]},
               {"kind": "pyramid", "near": NAN}, {"kind": "pyramid", "near": -1}, {"kind": "pyramid", "far": 0.5},
               {"kind": "pyramid", "far_width": 0}, {"kind": "pyramid", "far_height": "1"},
               {"kind": "box", "min": [0, 0], "max": [1, 1, 1]}, {"kind": "box", "min": [[0, 0, 0]], "max": [1, 1, 1]},
               {"kind": "box", "min": ["0", 0, 0], "max": [1, 1, 1]}, {"kind": "box", "min": [0, 0, 0], "max": [1, [1], 1]},
               {"kind": "box", "min": [0, 0, 0], "max": [1, NAN, 1]}, {"kind": "box", "min": [0, 0, 0], "max": [1, 0, 1]}],
}


@pytest.mark.parametrize("key, value", _cases(TRACKER_BAD))
def test_bad_tracker_value_is_a_config_error_naming_the_key(key, value):
    params = {**TRACKER_BASE, key: value}
    world, env = _session([TOOL])
    with world:
        _expect_config_error(lambda: open_device("trk", "tracker", params, env), f"devices.trk.{key}")


def test_tracker_opens_with_every_parameter_good():
    good = {**TRACKER_BASE, "mount": "world", "look_at": [0, 0, 0], "rate": 40, "marker_radius": 0.04,
            "noise_rms": 0.0, "orientation_noise_deg": 0, "dropout": 0, "occlusion": False, "ignore": ["probe"],
            "volume": {"kind": "box", "min": [-1, -1, 0], "max": [1, 1, 3]}}
    world, env = _session([TOOL])
    with world, open_device("trk", "tracker", good, env) as trk:
        s = trk.read()
        assert s.tools["probe_m"].visible  # 1.53 m straight ahead, inside the box, no noise
        assert abs(s.tools["probe_m"].T_tracker_tool[2, 3] - math.hypot(1.5, 0.3)) < 1e-9


# -------------------------------------------------------------------------------------------- world

BODY = {"name": "b", "kind": "primitive", "shape": "box", "size": 0.05}
WORLD_BAD = [
    *[("renderer", v) for v in (5, ["egl"], "")],
    *[("shading", v) for v in (5, ["ambient"], "flat")],
    *[("background", v) for v in ([0.5, 0.5], [0.5, NAN, 0.5], [2, 0, 0], [-0.1, 0, 0], "grey", [[0.5, 0.5, 0.5]])],
    *[("physics", v) for v in BAD_BOOL],
    *[("gravity", v) for v in BAD_VEC3],
    *[("near", v) for v in BAD_POSITIVE],
    *[("far", v) for v in BAD_POSITIVE + [0.005]],  # the last: not beyond the default near = 0.01
    ("bodies", "box"), ("bodies", {"name": "b"}), ("bodies[0]", ["b"]), ("bodies[0]", 5),
    ("lights", "sun"), ("lights[0]", 5),
]
LIGHT_BAD = {
    "direction": BAD_VEC3 + [[0, 0, 0]], "colour": BAD_VEC3 + [[-1, 0, 0]],
    "intensity": BAD_NONNEG, "ambient": BAD_NONNEG, "diffuse": BAD_NONNEG, "specular": BAD_NONNEG,
    "flicker": ["0.2", 0.2, [0.2]], "flicker.amplitude": BAD_NONNEG, "flicker.frequency": BAD_NONNEG,
}
BODY_BAD = [  # (body table, its bad key)
    *[({**BODY, "xyz": v}, "xyz") for v in BAD_VEC3],
    *[({**BODY, "rpy": v}, "rpy") for v in BAD_VEC3],
    *[({**BODY, "size": v}, "size") for v in BAD_POSITIVE + [[0.1, 0.1], [0.1, -0.1, 0.1], [[0.1, 0.1, 0.1]]]],
    *[({**BODY, "shape": "sphere", "size": v}, "size")  # a diameter ([d] is accepted too)
      for v in [v for v in BAD_POSITIVE if v != [1]] + [[0.1, 0.1], [-1]]],
    *[({**BODY, "shape": "cylinder", "size": v}, "size") for v in ([0.1], [0.1, 0], [[0.1], 0.1], "0.1 0.2")],
    *[({**BODY, "colour": v}, "colour") for v in ([1, 0], [2, 0, 0], [1, 0, NAN], [[1, 0, 0]], [1, [0], 0], "red")],
    *[({**BODY, "mass": v}, "mass") for v in BAD_NONNEG],
    *[({**BODY, "collision": v}, "collision") for v in BAD_BOOL],
    *[({**BODY, "shape": v}, "shape") for v in (5, ["box"])],
    *[({**BODY, "motion": {"kind": "sine", "axis": v}}, "motion.axis") for v in BAD_VEC3 + [[0, 0, 0]]],
    *[({**BODY, "motion": {"kind": "sine", k: v}}, f"motion.{k}")
      for k in ("amplitude", "frequency", "phase") for v in BAD_NUMBER],
    *[({**BODY, "motion": {"kind": "spin", "speed": v}}, "motion.speed") for v in BAD_NUMBER],
    ({**BODY, "motion": {"kind": "path", "times": [0, [1]], "xyz": [[0, 0, 0], [1, 0, 0]]}}, "motion.times"),
    ({**BODY, "motion": {"kind": "path", "times": ["0", "1"], "xyz": [[0, 0, 0], [1, 0, 0]]}}, "motion.times"),
    ({**BODY, "motion": {"kind": "path", "times": [0, 1], "xyz": [[0, 0, 0], [1, 0]]}}, "motion.xyz"),
    ({**BODY, "motion": {"kind": "path", "times": [0, 1], "xyz": [[0, 0, 0], [1, NAN, 0]]}}, "motion.xyz"),
    ({**BODY, "motion": {"kind": "path", "times": [0, 1], "xyz": [[0, 0, 0], [1, 0, 0]], "rpy": [0, 0, 0]}},
     "motion.rpy"),
    ({**BODY, "motion": {"kind": "path", "times": [0, 1], "xyz": [[0, 0, 0], [1, 0, 0]], "loop": "yes"}},
     "motion.loop"),
    *[({"name": "t", "kind": "urdf", "path": "tray/traybox.urdf", k: v}, k)
      for k, vs in (("scale", BAD_POSITIVE), ("fixed", BAD_BOOL), ("path", (5, ["a.urdf"]))) for v in vs],
    *[({"name": "m", "kind": "target", "image": "skimage:ihc", "size": v}, "size")
      for v in BAD_POSITIVE + [[0.1], [0.1, NAN], [[0.1, 0.1]]]],
    *[({"name": "m", "kind": "target", "image": "aruco:DICT_4X4_50:1", "marker_size": v}, "marker_size")
      for v in BAD_POSITIVE],
]


@pytest.mark.parametrize("key, value", [pytest.param(k, v, id=f"{k}={v!r}") for k, v in WORLD_BAD])
def test_bad_world_value_is_a_config_error_naming_the_key(key, value):
    top = key.split("[")[0]
    table = {top: [value] if "[" in key else value}
    _expect_config_error(lambda: SimWorld.from_config(table, seed=0).close(), f"sim.{key}")


@pytest.mark.parametrize("key, value", _cases(LIGHT_BAD))
def test_bad_light_value_is_a_config_error_naming_the_key(key, value):
    light = {"flicker": {key.split(".")[1]: value}} if key.startswith("flicker.") else {key: value}
    _expect_config_error(lambda: SimWorld.from_config({"lights": [light]}, seed=0).close(), f"sim.lights[0].{key}")


@pytest.mark.parametrize("body, key", [pytest.param(b, k, id=f"{k}={b.get(k.split('.')[0])!r}-{i}")
                                       for i, (b, k) in enumerate(BODY_BAD)])
def test_bad_body_value_is_a_config_error_naming_the_key(body, key):
    _expect_config_error(lambda: SimWorld.from_config({"bodies": [body]}, seed=0).close(), f"sim.bodies[0].{key}")


def test_world_builds_with_every_parameter_good():
    table = {"renderer": "tiny", "shading": "directional", "background": [0.1, 0.2, 0.3], "physics": False,
             "gravity": [0, 0, -9.81], "near": 0.02, "far": 5,
             "lights": [{"direction": [0, 0, 1], "colour": [1, 1, 1], "intensity": 1, "ambient": 0.5, "diffuse": 0.4,
                         "specular": 0.0, "flicker": {"amplitude": 0.1, "frequency": 2}}],
             "bodies": [{**BODY, "xyz": [0, 0, 0.1], "rpy": [0, 0, 45], "colour": [1, 0, 0], "mass": 0,
                         "collision": True, "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude": 0.01,
                                                       "frequency": 1, "phase": 0}},
                        {"name": "t", "kind": "urdf", "path": "tray/traybox.urdf", "scale": 0.5, "fixed": True},
                        {"name": "m", "kind": "target", "image": "aruco:DICT_4X4_50:1", "marker_size": 0.04},
                        {"name": "c", "kind": "primitive", "shape": "cylinder", "size": [0.02, 0.1],
                         "motion": {"kind": "path", "times": [0, 1], "xyz": [[0, 0, 0], [0.1, 0, 0]], "loop": True}}]}
    with SimWorld.from_config(table, seed=0) as w:
        assert set(w.bodies()) == {"b", "t", "m", "c"}
        assert w.near == 0.02 and w.far == 5.0
