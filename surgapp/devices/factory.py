"""Opening devices from a session's ``[devices.<role>]`` tables by backend name.

Backends register like plugins, through entry points: the group ``surgapp.devices`` maps
``"<kind>.<backend>"`` (kind camera, tracker or robot) to ``"module:callable"``, e.g. in a lab's own
``pyproject.toml``::

    [project.entry-points."surgapp.devices"]
    "camera.mylab-usb3" = "mylab_devices.camera:open_camera"

surgapp's own backends are registered the same way in its ``pyproject.toml``.  Nothing is imported until
a session uses a backend.  ``BACKENDS[kind]`` is the merged table (name -> "module:callable") and also
takes in-process registrations (tests, embedding: ``BACKENDS["camera"]["fake"] = "mod:fn"``).

A factory is called as ``factory(role, params, env)`` where ``params`` is the table without ``backend``
(and without ``record``, which ``open_device`` handles for every camera/tracker backend); it raises
ConfigError for a bad parameter (listing valid ones) and DeviceError when the device cannot be opened.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import math
import sys
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from surgapp.errors import ConfigError
from surgapp.validation import nearest

DEVICE_GROUP = "surgapp.devices"
KINDS = ("camera", "tracker", "robot")


class BackendTable(MutableMapping):
    """One kind's backends, name -> "module:callable": the installed entry points, then in-process additions."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._local: dict[str, str] = {}

    def _merged(self) -> dict[str, str]:
        merged = dict(_installed()[0].get(self.kind, {}))
        merged.update(self._local)
        return merged

    def __getitem__(self, name: str) -> str:
        return self._merged()[name]

    def __setitem__(self, name: str, target: str) -> None:
        if not isinstance(target, str) or target.count(":") != 1:
            raise ValueError(f"backend {self.kind}.{name}: expected 'module:callable', got {target!r}")
        self._local[name] = target

    def __delitem__(self, name: str) -> None:
        del self._local[name]  # an installed backend is removed by uninstalling its package

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._merged()))

    def __len__(self) -> int:
        return len(self._merged())

    def __repr__(self) -> str:
        return f"BackendTable({self.kind!r}, {self._merged()!r})"


#: kind -> its BackendTable
BACKENDS: dict[str, BackendTable] = {kind: BackendTable(kind) for kind in KINDS}

_CACHE: dict[tuple, tuple[dict[str, dict[str, str]], dict[str, str]]] = {}


def _installed() -> tuple[dict[str, dict[str, str]], dict[str, str]]:
    """The entry points of ``surgapp.devices`` as kind -> name -> target, and problems by entry-point name
    (malformed or registered twice); read once per ``sys.path``."""
    key = tuple(sys.path)
    if key not in _CACHE:
        tables: dict[str, dict[str, str]] = {kind: {} for kind in KINDS}
        problems: dict[str, str] = {}
        for ep in md.entry_points(group=DEVICE_GROUP):
            kind, dot, name = ep.name.partition(".")
            if not dot or kind not in KINDS or not name:
                problems[ep.name] = (f"entry point {ep.name!r} = {ep.value!r} in group {DEVICE_GROUP}: name it "
                                     f"'<kind>.<backend>' with kind one of {', '.join(KINDS)}")
                continue
            previous = tables[kind].get(name)
            if previous is not None and previous != ep.value:
                both = " and ".join(sorted((previous, ep.value)))
                problems[ep.name] = f"registered twice ({both}); uninstall one of them"
            tables[kind][name] = ep.value
        _CACHE.clear()
        _CACHE[key] = (tables, problems)
    return _CACHE[key]


def backend_problems() -> dict[str, str]:
    """Installed device entry points that are malformed or registered twice, with the reason."""
    return dict(_installed()[1])


@dataclass
class DeviceEnv:
    """What a backend factory may use: the registry, the session clock, seed, the shared sim world."""

    frames: Any
    clock: Callable[[], float]
    seed: int = 0
    allow_motion: bool = False
    world_factory: Callable[[], Any] | None = None
    #: camera roles the plugin calibrates itself (``DeviceRole(needs_calibration=False)``): a camera without a
    #: calibration file opens with an approximate K instead of refusing
    calibrates: frozenset[str] = frozenset()
    _world: Any = field(default=None, repr=False)

    def world(self) -> Any:
        """The session's one SimWorld, created on first use by a simulated backend."""
        if self._world is None:
            if self.world_factory is None:
                raise ConfigError("a simulated device needs the session's [sim] world, but none was set up")
            self._world = self.world_factory()
        return self._world


def backend_names(kind: str) -> list[str]:
    """The backend names of a device kind, sorted ([] for an unknown kind)."""
    return sorted(BACKENDS[kind]) if kind in BACKENDS else []


def open_device(role: str, kind: str, table: dict, env: DeviceEnv) -> Any:
    """Create (not yet open) the device for ``[devices.<role>]``; ConfigError for an unknown backend."""
    if kind not in BACKENDS:
        raise ConfigError(f"devices.{role}: unknown device kind {kind!r}; valid: {', '.join(sorted(BACKENDS))}")
    params = dict(table)
    name = params.pop("backend", None)
    if not isinstance(name, str):
        raise ConfigError(f"devices.{role}.backend: missing; valid {kind} backends: {', '.join(backend_names(kind))}")
    problem = backend_problems().get(f"{kind}.{name}")
    if problem:
        raise ConfigError(f"devices.{role}.backend: {kind} backend {name!r} is {problem}")
    target = BACKENDS[kind].get(name)
    if target is None:
        raise ConfigError(f"devices.{role}.backend: unknown {kind} backend {name!r}{nearest(name, backend_names(kind))}; "
                          f"valid: {', '.join(backend_names(kind))}")
    # ``record = "DIR"`` works for every camera/tracker backend: the stream is saved in the playback format.
    record = params.pop("record", None) if kind in ("camera", "tracker") else None
    if record is not None and not isinstance(record, str):
        raise ConfigError(f"devices.{role}.record: expected a folder path (string), got {record!r}")
    record_format = params.pop("record_format", "png") if kind == "camera" else "png"
    from surgapp.devices.record import IMAGE_FORMATS
    if record_format not in IMAGE_FORMATS:
        raise ConfigError(f"devices.{role}.record_format: expected \"png\" (compressed) or \"bmp\" "
                          f"(uncompressed, for high frame rates), got {record_format!r}")
    module, attr = target.split(":")
    factory = getattr(importlib.import_module(module), attr)
    takes_approximate = "approximate_intrinsics" in getattr(factory, "params", ())
    if role in env.calibrates and "calibration" not in params and takes_approximate:
        params["approximate_intrinsics"] = True  # what this run calibrates has no calibration yet
    device = factory(role, params, env)
    if record:
        from surgapp.devices.record import with_recording
        device = with_recording(device, record, record_format)
    return device


def takes(valid: Mapping[str, Any]) -> Callable[[Callable], Callable]:
    """Declare the parameters a backend factory accepts (``backend_params`` reads them: a session whose
    ``--set devices.ROLE.backend`` switches backends drops the file's keys the new backend does not take)."""
    def mark(factory: Callable) -> Callable:
        factory.params = frozenset(valid)
        return factory
    return mark


def backend_params(kind: str, name: str) -> frozenset[str] | None:
    """The parameter names backend ``name`` of ``kind`` takes (``record`` included for cameras and trackers,
    ``record_format`` for cameras);
    None when the backend is unknown or does not declare them with ``takes``."""
    target = BACKENDS[kind].get(name) if kind in BACKENDS else None
    if target is None:
        return None
    module, attr = target.split(":")
    keys = getattr(getattr(importlib.import_module(module), attr, None), "params", None)
    if keys is None:
        return None
    return frozenset(keys) | {"camera": {"record", "record_format"}, "tracker": {"record"}}.get(kind, frozenset())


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
