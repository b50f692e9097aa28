"""Opening devices from a session's ``[devices.<role>]`` tables by backend name.

Backends are named ``"module:callable"`` so nothing heavy is imported until a session uses it.
A factory is called as ``factory(role, params, env)`` where ``params`` is the table without
``backend`` (and without ``record``, which ``open_device`` handles for every camera/tracker backend); it raises ConfigError for a bad parameter (listing valid ones) and DeviceError when the
device cannot be opened.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Callable

from surgapp.errors import ConfigError
from surgapp.validation import nearest

#: kind -> backend name -> "module:callable".  Extended by the modules that implement backends.
BACKENDS: dict[str, dict[str, str]] = {
    "camera": {
        "sim": "surgapp.sim.camera:open_sim_camera",
        "opencv": "surgapp.devices.opencv_camera:open_opencv_camera",
        "playback": "surgapp.devices.playback:open_playback_camera",
        "igtl": "surgapp.devices.igtl:open_igtl_camera",
    },
    "tracker": {
        "sim": "surgapp.sim.tracker:open_sim_tracker",
        "playback": "surgapp.devices.playback:open_playback_tracker",
        "igtl": "surgapp.devices.igtl:open_igtl_tracker",
        "ndi": "surgapp.devices.ndi:open_ndi_tracker",
    },
    "robot": {
        "sim-panda": "surgapp.sim.panda:open_sim_panda",
        "sim-psm": "surgapp.sim.psm:open_sim_psm",
        "dvrk": "surgapp.devices.robots_real:open_dvrk_psm",
        "franka": "surgapp.devices.robots_real:open_franka",
    },
}


@dataclass
class DeviceEnv:
    """What a backend factory may use: the registry, the session clock, seed, the shared sim world."""

    frames: Any
    clock: Callable[[], float]
    seed: int = 0
    allow_motion: bool = False
    world_factory: Callable[[], Any] | None = None
    _world: Any = field(default=None, repr=False)

    def world(self) -> Any:
        """The session's one SimWorld, created on first use by a simulated backend."""
        if self._world is None:
            if self.world_factory is None:
                raise ConfigError("a simulated device needs the session's [sim] world, but none was set up")
            self._world = self.world_factory()
        return self._world


def backend_names(kind: str) -> list[str]:
    return sorted(BACKENDS.get(kind, {}))


def open_device(role: str, kind: str, table: dict, env: DeviceEnv) -> Any:
    """Create (not yet open) the device for ``[devices.<role>]``; ConfigError for an unknown backend."""
    if kind not in BACKENDS:
        raise ConfigError(f"devices.{role}: unknown device kind {kind!r}; valid: {', '.join(sorted(BACKENDS))}")
    params = dict(table)
    name = params.pop("backend", None)
    if not isinstance(name, str):
        raise ConfigError(f"devices.{role}.backend: missing; valid {kind} backends: {', '.join(backend_names(kind))}")
    target = BACKENDS[kind].get(name)
    if target is None:
        raise ConfigError(f"devices.{role}.backend: unknown {kind} backend {name!r}{nearest(name, backend_names(kind))}; "
                          f"valid: {', '.join(backend_names(kind))}")
    # ``record = "DIR"`` works for every camera/tracker backend: the stream is saved in the playback format.
    record = params.pop("record", None) if kind in ("camera", "tracker") else None
    if record is not None and not isinstance(record, str):
        raise ConfigError(f"devices.{role}.record: expected a folder path (string), got {record!r}")
    module, attr = target.split(":")
    factory = getattr(importlib.import_module(module), attr)
    device = factory(role, params, env)
    if record:
        from surgapp.devices.record import with_recording
        device = with_recording(device, record)
    return device


def check_params(role: str, params: dict, valid: dict[str, type]) -> dict:
    """Reject unknown or mistyped backend parameters with the nearest valid name; returns ``params``."""
    for key, value in params.items():
        if key not in valid:
            raise ConfigError(f"devices.{role}.{key}: unknown parameter{nearest(key, list(valid))}; "
                              f"valid: {', '.join(sorted(valid))}")
        expected = valid[key]
        ok = isinstance(value, expected) and not (isinstance(value, bool) and expected in (int, float))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise ConfigError(f"devices.{role}.{key}: expected {getattr(expected, '__name__', expected)}, got {value!r}")
        if expected is float and not math.isfinite(value):  # TOML has nan and inf literals
            raise ConfigError(f"devices.{role}.{key}: expected a finite number, got {value!r}")
    return params
