"""The simulated optical tracker backend (``backend = "sim"``): an NDI Polaris-like camera bar.

Session file::

    [devices.tracker]
    backend = "sim"
    frame = "polaris"            # registry frame of the tracker (a world body of that name, or placed below)
    mount = "world"; xyz = [0, -1.5, 0.5]; look_at = [0, 0, 0]    # or rpy; ignored when frame is a body
    tools = {probe = "probe_body", tip = "psm_tool_tip"}          # tool name -> observed registry frame
    # (a list ["probe_body"] names each tool "<frame>_tracked")
    rate = 20.0                  # Hz
    noise_rms = 0.00025          # m, 3D RMS position noise (isotropic: sigma per axis = noise_rms / sqrt(3))
    marker_radius = 0.05         # m; orientation noise 3D RMS angle = noise_rms / marker_radius (rad)
    orientation_noise_deg = 0.29 # optional override of that angle
    volume = {kind = "pyramid", near = 0.95, far = 2.4, far_width = 1.566, far_height = 1.312}
    # or {kind = "box", min = [...], max = [...]} in the tracker frame; or {kind = "none"}
    dropout = 0.01               # probability per tool per sample of a missed sample
    distortion = {magnitude = 0.0002, wavelength = 0.6}   # fixed position-dependent error (sim/tracker_distortion.py)
    occlusion = true             # line of sight by SimWorld.ray_test
    ignore = ["panda"]           # bodies that never occlude (the tool's own body is always ignored)

The tracker frame follows the camera convention: z forward (the viewing direction), x right, y
down.  The default volume approximates a Polaris Vega's pyramid (0.95-2.4 m, 1.566 x 1.312 m at
the far end).  ``read()`` advances the clock to the next sample time (k / rate), observes the
ground truth ``T_<tracker>_<frame>`` from the registry, and publishes the noisy measurement as
``T_<tracker>_<tool>`` with the sample's stamp.  ``quality`` is the magnitude (m) of this
sample's simulated position error.
"""

from __future__ import annotations

import math
import zlib
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.devices.base import ToolSample, Tracker, TrackerSample
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.errors import ConfigError, DeviceError
from surgapp.validation import nearest
from surgapp.sim import params as V
from surgapp.sim.tracker_distortion import TrackerDistortion
from surgapp.sim.world import SimWorld, mount_pose

_PARAMS: dict[str, Any] = {
    "frame": str, "mount": str, "xyz": list, "rpy": list, "look_at": list, "tools": (dict, list), "rate": float,
    "noise_rms": float, "marker_radius": float, "orientation_noise_deg": float, "volume": dict,
    "dropout": float, "occlusion": bool, "ignore": list, "distortion": dict,
}

POLARIS_VOLUME = {"kind": "pyramid", "near": 0.95, "far": 2.4, "far_width": 1.566, "far_height": 1.312}


class WorkingVolume:
    """Where the tracker can measure, in its own frame: a viewing pyramid (frustum) or an axis-aligned box."""

    def __init__(self, spec: dict | None, where: str = "volume") -> None:
        if spec is not None and not isinstance(spec, dict):
            raise ConfigError(f"{where}: expected a table like {{kind = \"pyramid\", near = 0.95, far = 2.4}}, got {spec!r}")
        spec = dict(POLARIS_VOLUME if spec is None else spec)
        self.kind = spec.pop("kind", "pyramid")
        keys = {"pyramid": {"near", "far", "far_width", "far_height"}, "box": {"min", "max"}, "none": set()}
        if self.kind not in keys:
            raise ConfigError(f"{where}.kind: unknown volume {self.kind!r}{nearest(str(self.kind), list(keys))}; "
                              f"valid: {', '.join(keys)}")
        for k in spec:
            if k not in keys[self.kind]:
                raise ConfigError(f"{where}.{k}: unknown key for a {self.kind} volume"
                                  f"{nearest(k, sorted(keys[self.kind]))}; valid: {', '.join(sorted(keys[self.kind]))}")
        if self.kind == "pyramid":
            v = {**POLARIS_VOLUME, **spec}
            self.near = V.number(f"{where}.near", v["near"], lo=0)
            self.far = V.number(f"{where}.far", v["far"], lo=self.near, lo_open=True)
            self.tan_x = V.number(f"{where}.far_width", v["far_width"], lo=0, lo_open=True) / 2 / self.far
            self.tan_y = V.number(f"{where}.far_height", v["far_height"], lo=0, lo_open=True) / 2 / self.far
        elif self.kind == "box":
            if "min" not in spec or "max" not in spec:
                raise ConfigError(f"{where}: a box volume needs min = [x, y, z] and max = [x, y, z] (m)")
            self.lo = V.vector(f"{where}.min", spec["min"], 3)
            self.hi = V.vector(f"{where}.max", spec["max"], 3)
            if np.any(self.lo >= self.hi):
                raise ConfigError(f"{where}.max: box min/max must be [x, y, z] with min < max, got "
                                  f"min={spec['min']!r}, max={spec['max']!r}")

    def contains(self, p: np.ndarray) -> bool:
        """Is the point ``p`` (tracker frame, m) inside?"""
        x, y, z = p
        if self.kind == "none":
            return True
        if self.kind == "box":
            return bool(np.all(p >= self.lo) and np.all(p <= self.hi))
        return bool(self.near <= z <= self.far and abs(x) <= z * self.tan_x and abs(y) <= z * self.tan_y)


class SimTracker(Tracker):
    """Samples the registry's ground truth of each tool frame in the tracker frame, with a Polaris-like model."""

    backend = "sim"

    def __init__(self, role: str, world: SimWorld, frames: Any, *, frame: str, tools: dict[str, str],
                 mount: str = "world", T_mount_tracker: np.ndarray | None = None, rate: float = 20.0,
                 noise_rms: float = 0.00025, orientation_noise_rad: float | None = None, marker_radius: float = 0.05,
                 volume: WorkingVolume | None = None, dropout: float = 0.0, occlusion: bool = True,
                 ignore: tuple[str, ...] = (), seed: int = 0, distortion: TrackerDistortion | None = None) -> None:
        super().__init__(role)
        self.distortion = distortion
        if rate <= 0:
            raise ConfigError(f"devices.{role}.rate: must be positive (Hz), got {rate}")
        if noise_rms < 0 or not 0 <= dropout < 1 or marker_radius <= 0:
            raise ConfigError(f"devices.{role}: need noise_rms >= 0, 0 <= dropout < 1 and marker_radius > 0")
        if frames is None:
            raise ConfigError(f"devices.{role}: the simulated tracker needs the session's frame registry")
        self.world, self.frames = world, frames
        self.frame, self.mount = frame, mount
        self.T_mount_tracker = np.eye(4) if T_mount_tracker is None else np.asarray(T_mount_tracker, dtype=float)
        self.tool_frames = dict(tools)
        self.tools = list(tools)
        self.rate = float(rate)
        self.noise_rms = float(noise_rms)
        self.orientation_noise_rad = noise_rms / marker_radius if orientation_noise_rad is None \
            else float(orientation_noise_rad)
        self.volume = volume or WorkingVolume(None)
        self.dropout, self.occlusion, self.ignore = float(dropout), bool(occlusion), set(ignore)
        self._rng = np.random.default_rng([int(seed), zlib.crc32(role.encode())])
        self._is_body = frame in world.bodies()
        self._next_k: int | None = None
        for name, observed in self.tool_frames.items():
            if name in world.bodies():
                raise ConfigError(f"devices.{role}.tools: tool name {name!r} is a world body's frame; the measured "
                                  f"tool needs its own name (e.g. {name + '_tracked'!r} = {observed!r})")

    def open(self) -> "SimTracker":
        if not self._is_body:
            self.frames.set(self.mount, self.frame, self.T_mount_tracker, static=True,
                            source=f"sim tracker {self.role}")
        return self

    def _owner_body(self, observed: str) -> str | None:
        """The world body a tool frame rides on (itself, or the nearest body on its registry path to world)."""
        bodies = set(self.world.bodies())
        try:
            path = self.frames.path("world", observed)
        except Exception:
            return observed if observed in bodies else None
        for f in reversed(path):
            if f in bodies:
                return f
        return None

    def _visible(self, T_world_tracker: np.ndarray, T_world_tool: np.ndarray, observed: str,
                 T_tracker_tool: np.ndarray) -> bool:
        if not self.volume.contains(T_tracker_tool[:3, 3]):
            return False
        if self.occlusion:
            skip = set(self.ignore)
            for f in (observed, self._owner_body(observed), self.frame if self._is_body else None):
                if f:
                    skip.add(f)
            if self.world.ray_test(T_world_tracker[:3, 3], T_world_tool[:3, 3], ignore=skip) is not None:
                return False
        return True

    def _noisy(self, T: np.ndarray) -> tuple[np.ndarray, float]:
        dp = self._rng.normal(scale=self.noise_rms / math.sqrt(3), size=3)
        dr = self._rng.normal(scale=self.orientation_noise_rad / math.sqrt(3), size=3)
        out = T.copy()
        out[:3, :3] = Rotation.from_rotvec(dr).as_matrix() @ T[:3, :3]
        out[:3, 3] = T[:3, 3] + dp
        return out, float(np.linalg.norm(dp))

    def read(self, timeout: float = 1.0) -> TrackerSample:
        """Advance the clock to the next sample time, observe every tool, publish the visible ones."""
        now = self.world.clock()
        k = math.ceil(now * self.rate - 1e-9)
        if self._next_k is not None:
            k = max(k, self._next_k)
        t = k / self.rate
        self.world.step(max(t - now, 0.0))
        t = self.world.clock()
        self._next_k = k + 1
        try:
            T_world_tracker = self.frames.lookup("world", self.frame)
        except Exception as e:
            raise DeviceError(f"tracker {self.role!r}: its pose T_world_{self.frame} is unknown ({e})") from None
        tools: dict[str, ToolSample] = {}
        for name, observed in self.tool_frames.items():
            try:
                T_world_tool = self.frames.lookup("world", observed)
            except Exception:
                tools[name] = ToolSample(None)  # the tool's frame is not (yet) in the registry
                continue
            T_true = np.linalg.inv(T_world_tracker) @ T_world_tool
            if not self._visible(T_world_tracker, T_world_tool, observed, T_true) or \
                    (self.dropout > 0 and self._rng.random() < self.dropout):
                tools[name] = ToolSample(None)
                continue
            T_meas, err = self._noisy(self.distortion.apply(T_true) if self.distortion else T_true)
            self.frames.set(self.frame, name, T_meas, stamp=t, source=f"sim tracker {self.role}")
            tools[name] = ToolSample(T_meas, quality=err)
        return TrackerSample(t, tools)


@takes(_PARAMS)
def open_sim_tracker(role: str, params: dict, env: DeviceEnv) -> SimTracker:
    """Factory for ``backend = "sim"`` trackers (see the module docstring for the parameters)."""
    check_params(role, params, _PARAMS)
    tools = params.get("tools")
    if not tools:
        raise ConfigError(f"devices.{role}.tools: list the tracked tools, e.g. tools = {{probe = \"probe_body\"}}")
    if isinstance(tools, list):
        if not all(isinstance(t, str) for t in tools):
            raise ConfigError(f"devices.{role}.tools: a list of registry frame names, got {tools!r}")
        tools = {f"{t}_tracked": t for t in tools}
    elif not all(isinstance(v, str) for v in tools.values()):
        raise ConfigError(f"devices.{role}.tools: map each tool name to a registry frame name")
    key = f"devices.{role}"
    if any(not (isinstance(k, str) and k.strip()) for k in tools) or \
            any(not (isinstance(v, str) and v.strip()) for v in tools.values()):
        raise ConfigError(f"{key}.tools: tool names and registry frames must be non-empty names, got {tools!r}")
    T = mount_pose(params, key)
    frame, mount = V.name(f"{key}.frame", params.get("frame", role)), V.name(f"{key}.mount", params.get("mount", "world"))
    rate = V.number(f"{key}.rate", params.get("rate", 20.0), lo=0, lo_open=True)
    noise_rms = V.number(f"{key}.noise_rms", params.get("noise_rms", 0.00025), lo=0)
    marker_radius = V.number(f"{key}.marker_radius", params.get("marker_radius", 0.05), lo=0, lo_open=True)
    dropout = V.number(f"{key}.dropout", params.get("dropout", 0.0), lo=0, hi=1, hi_open=True)
    occlusion = V.boolean(f"{key}.occlusion", params.get("occlusion", True))
    ignore = V.names(f"{key}.ignore", params.get("ignore", []))
    orient = params.get("orientation_noise_deg")
    if orient is not None:
        orient = V.number(f"{key}.orientation_noise_deg", orient, lo=0)
    return SimTracker(
        role, env.world(), env.frames, frame=frame, tools=tools, mount=mount, T_mount_tracker=T, rate=rate,
        noise_rms=noise_rms, orientation_noise_rad=None if orient is None else math.radians(orient),
        marker_radius=marker_radius, volume=WorkingVolume(params.get("volume"), f"{key}.volume"),
        dropout=dropout, occlusion=occlusion, ignore=ignore, seed=env.seed,
        distortion=TrackerDistortion.from_param(params.get("distortion"), f"{key}.distortion", env.seed))
