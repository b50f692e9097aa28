"""The plugin contract: what a plugin declares and what the core calls.

A plugin is a class registered under the entry-point group ``surgapp.plugins``.  Its logic
runs headless (``run``); a Qt panel, if any, is named by import path in ``panel`` so only
the GUI ever imports it.
"""

from __future__ import annotations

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
    """One configuration parameter of a plugin, with its default and its validation."""

    name: str
    type: type
    default: Any
    help: str = ""
    choices: tuple | None = None
    min: float | None = None
    max: float | None = None
    unit: str = ""

    def validate(self, value: Any, where: str = "params") -> Any:
        """Return ``value`` converted to this parameter's type, or raise ConfigError saying what was expected."""
        key = f"{where}.{self.name}"
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if self.type is not bool and isinstance(value, bool) or not isinstance(value, self.type):
            raise ConfigError(f"{key}: expected {_TYPE_NAMES.get(self.type, self.type.__name__)}, "
                              f"got {value!r} ({type(value).__name__})")
        if isinstance(value, float) and value != value:  # NaN passes every min/max comparison
            raise ConfigError(f"{key}: expected a number, got nan")
        if self.choices is not None:
            items = value if isinstance(value, list) else [value]
            for item in items:
                if item not in self.choices:
                    raise ConfigError(f"{key}: {item!r} is not one of {', '.join(map(repr, self.choices))}")
        if self.min is not None and value < self.min:
            raise ConfigError(f"{key}: {value!r} is below the minimum {self.min}")
        if self.max is not None and value > self.max:
            raise ConfigError(f"{key}: {value!r} is above the maximum {self.max}")
        return value


@dataclass(frozen=True)
class DeviceRole:
    """A device a plugin needs, by role name (the session's ``[devices.<role>]`` table) and kind."""

    role: str
    kind: str  # "camera" | "tracker" | "robot"
    optional: bool = False
    help: str = ""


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

    def defaults(self) -> dict:
        """The default configuration (the ``[params]`` a session gets when it sets none)."""
        return {p.name: p.default for p in self.params}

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
