"""The plugin contract: what a plugin declares and what the core calls.

A plugin is a class registered under the entry-point group ``surgapp.plugins``.  Its logic
runs headless (``run``); a Qt panel, if any, is named by import path in ``panel`` so only
the GUI ever imports it.

The module holding the class must be light: at its top only the standard library,
``surgapp.plugin`` and ``surgapp.errors``; numpy, OpenCV and the plugin's algorithm modules are
imported inside ``run`` (and ``validate``/``blueprint`` when they need them).  Listing plugins then
reads the class attributes without importing any algorithm stack.

What the core calls, in order: ``validate(params)`` once, when the session is loaded (its result is
the ``config`` that ``run`` gets: defaults filled, every value of its declared type);
``run(ctx, config)`` with a ``surgapp.plugin.context.RunContext``; ``blueprint()`` for the recording.

Panel hooks.  ``panel = "module:factory"``: the GUI calls ``factory(main_window) -> QWidget`` when the
plugin is selected, then, if the widget has them:

- ``update_scene(scene)`` on each view refresh, with the run's ``surgapp.plugin.visuals.Scene``; typed
  state is in its ``Status`` items (``scene.items[key].fields["R"]``), never text to parse;
- ``update_results(results)`` when a run ends (or a past run is shown), with ``results.json``'s ``data``
  dict; metrics are numbers (``results["metrics"]`` when the plugin put them there).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Mapping

from surgapp.errors import ConfigError
from surgapp.validation import nearest

if TYPE_CHECKING:
    from surgapp.plugin.context import RunContext

ENTRY_POINT_GROUP = "surgapp.plugins"

_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true/false",
               list: "a list", dict: "a table"}


@dataclass(frozen=True)
class Param:
    """One configuration parameter of a plugin, with its default and its validation.

    A list parameter may type its elements: ``Param("xs", list, [], item=float, min_len=1, max_len=8)``;
    then ``choices``, ``min`` and ``max`` apply to each element.  ``item=dict`` is a list of tables (a TOML
    array of tables), whose contents the plugin's ``validate`` checks further.
    """

    name: str
    type: type
    default: Any
    help: str = ""
    choices: tuple | None = None
    min: float | None = None
    max: float | None = None
    unit: str = ""
    item: type | None = None
    min_len: int | None = None
    max_len: int | None = None

    def __post_init__(self) -> None:
        if (self.item is not None or self.min_len is not None or self.max_len is not None) and self.type is not list:
            raise TypeError(f"Param {self.name!r}: item, min_len and max_len are for list parameters")
        if self.item is not None and self.item not in _TYPE_NAMES:
            raise TypeError(f"Param {self.name!r}: item must be one of int, float, str, bool, list, dict")

    def validate(self, value: Any, where: str = "params") -> Any:
        """Return ``value`` converted to this parameter's type, or raise ConfigError saying what was expected."""
        key = f"{where}.{self.name}"
        value = _typed(value, self.type, key)
        if self.type is list:
            if self.min_len is not None and len(value) < self.min_len:
                raise ConfigError(f"{key}: expected at least {self.min_len} element{'s' * (self.min_len != 1)}, "
                                  f"got {len(value)}")
            if self.max_len is not None and len(value) > self.max_len:
                raise ConfigError(f"{key}: expected at most {self.max_len} element{'s' * (self.max_len != 1)}, "
                                  f"got {len(value)}")
            items = [_typed(v, self.item, f"{key}[{i}]") if self.item is not None else v for i, v in enumerate(value)]
            for i, v in enumerate(items):
                self._check_bounds(v, f"{key}[{i}]")
            return items
        self._check_bounds(value, key)
        return value

    def _check_bounds(self, value: Any, key: str) -> None:
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(repr, self.choices))}")
        if self.min is None and self.max is None:
            return
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r} ({type(value).__name__})")
        if self.min is not None and value < self.min:
            raise ConfigError(f"{key}: {value!r} is below the minimum {self.min}")
        if self.max is not None and value > self.max:
            raise ConfigError(f"{key}: {value!r} is above the maximum {self.max}")


def _typed(value: Any, expected: type, key: str) -> Any:
    """``value`` as ``expected`` (an int is a float; a bool is no number), or ConfigError naming ``key``."""
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if expected is not bool and isinstance(value, bool) or not isinstance(value, expected):
        raise ConfigError(f"{key}: expected {_TYPE_NAMES.get(expected, expected.__name__)}, "
                          f"got {value!r} ({type(value).__name__})")
    if isinstance(value, float) and not math.isfinite(value):  # NaN passes every min/max comparison
        raise ConfigError(f"{key}: expected a finite number, got {value}")
    return value


@dataclass(frozen=True)
class DeviceRole:
    """A device a plugin needs, by role name (the session's ``[devices.<role>]`` table) and kind."""

    role: str
    kind: str  # "camera" | "tracker" | "robot"
    optional: bool = False
    help: str = ""
    #: False for a camera the plugin calibrates itself: opened with an approximate K when it has no calibration
    needs_calibration: bool = True


@dataclass
class Results:
    """What ``Plugin.run`` returns: JSON-serialisable results and the headline metrics for run.json."""

    data: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


class Plugin:
    """Base class of every surgapp plugin.  Subclasses set the class attributes and implement ``run``."""

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    description: ClassVar[str] = ""
    params: ClassVar[tuple[Param, ...]] = ()
    devices: ClassVar[tuple[DeviceRole, ...]] = ()
    #: "module:attribute" of a Qt panel factory, imported only by the GUI.
    panel: ClassVar[str | None] = None
    #: modules ``run`` imports (its algorithm, the libraries it needs): listing plugins checks that they are
    #: installed without importing them, ``surgapp plugins --check`` imports them; a failure marks the plugin
    #: broken, with the reason, instead of hiding it.
    requires: ClassVar[tuple[str, ...]] = ()

    def defaults(self) -> dict:
        """The default configuration (the ``[params]`` a session gets when it sets none)."""
        return {p.name: copy.deepcopy(p.default) for p in self.params}

    def validate(self, params: Mapping[str, Any]) -> dict:
        """Defaults overlaid with ``params``, each checked; unknown keys name the nearest valid one."""
        by_name = {p.name: p for p in self.params}
        unknown = [k for k in params if k not in by_name]
        if unknown:
            k = unknown[0]
            raise ConfigError(f"params.{k}: unknown parameter of plugin {self.name!r}{nearest(k, list(by_name))}; "
                              f"valid: {', '.join(sorted(by_name)) or 'none'}")
        config = self.defaults()
        for k, v in params.items():
            config[k] = by_name[k].validate(v)
        return config

    def run(self, ctx: "RunContext", config: dict) -> Results:
        """Do the plugin's work headless; record through ``ctx.recorder``; return results."""
        raise NotImplementedError

    def blueprint(self) -> Any | None:
        """The default rerun blueprint for this plugin's recordings, or None for rerun's own layout."""
        return None
