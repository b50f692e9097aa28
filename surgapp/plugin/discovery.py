"""Finding plugins: every entry point in the group ``surgapp.plugins``, loaded one by one.

A plugin that fails to import, or that is not a ``surgapp.plugin.Plugin`` subclass, is reported in
``Catalog.errors`` by entry-point name with the reason; the others still load.
"""

from __future__ import annotations

import importlib.metadata as md
from dataclasses import dataclass, field
from typing import Iterable

from surgapp.errors import ConfigError
from surgapp.plugin.contract import ENTRY_POINT_GROUP, Plugin
from surgapp.validation import nearest


@dataclass(frozen=True)
class Catalog:
    """The plugins found (name -> Plugin subclass) and the ones that failed (name -> reason)."""

    plugins: dict[str, type[Plugin]] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    #: every registered name, loaded or not (``discover(only=...)`` loads a subset)
    registered: tuple[str, ...] = ()

    def get(self, name: str) -> type[Plugin]:
        """The plugin class for ``name``; ConfigError listing the available ones (and why ``name`` failed)."""
        if name in self.plugins:
            return self.plugins[name]
        known = sorted(set(self.plugins) | set(self.registered) - set(self.errors))
        available = ", ".join(known) or "none"
        if name in self.errors:
            raise ConfigError(f"plugin {name!r} failed to load: {self.errors[name]}; available plugins: {available}")
        raise ConfigError(f"unknown plugin {name!r}{nearest(name, known)}; available plugins: {available}")

    @classmethod
    def of(cls, *plugin_classes: type[Plugin]) -> "Catalog":
        """A catalog of given classes (tests, embedding) without entry points."""
        return cls({p.name: p for p in plugin_classes}, {})


def discover(group: str = ENTRY_POINT_GROUP, *, only: Iterable[str] | None = None) -> Catalog:
    """Load every entry point of ``group`` (or just those named in ``only``); never raises for a broken plugin.

    ``only`` keeps ``surgapp run`` from importing every installed plugin to start one.
    """
    plugins: dict[str, type[Plugin]] = {}
    errors: dict[str, str] = {}
    seen: dict[str, str] = {}
    wanted = None if only is None else set(only)
    eps = sorted(md.entry_points(group=group), key=lambda e: e.name)
    for ep in eps:
        if wanted is not None and ep.name not in wanted:
            continue
        if ep.name in seen:
            if seen[ep.name] != ep.value:
                errors[ep.name] = f"registered twice ({seen[ep.name]} and {ep.value}); uninstall one of them"
                plugins.pop(ep.name, None)
            continue
        seen[ep.name] = ep.value
        try:
            obj = ep.load()
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - any import-time failure (even sys.exit) is reported
            errors[ep.name] = f"cannot import {ep.value}: {type(exc).__name__}: {exc}"
            continue
        reason = _check(ep.name, obj)
        if reason:
            errors[ep.name] = f"{ep.value}: {reason}"
        else:
            plugins[ep.name] = obj
    return Catalog(plugins, errors, tuple(sorted({ep.name for ep in eps})))


def _check(name: str, obj: object) -> str:
    if not (isinstance(obj, type) and issubclass(obj, Plugin)):
        return f"is {type(obj).__name__} {obj!r}, not a subclass of surgapp.plugin.Plugin"
    if obj.name != name:
        return f"its name attribute is {obj.name!r} but it is registered as {name!r}; make them equal"
    if obj.run is Plugin.run:
        return "does not implement run(ctx, config)"
    return ""
