"""Finding plugins: every entry point in the group ``surgapp.plugins``, loaded one by one.

The entry-point module of a plugin is light (see ``surgapp.plugin.contract``), so loading it gives the
plugin's name, title, parameters, device roles and panel without importing its algorithm.  What ``run``
needs is declared in ``Plugin.requires`` and checked separately: by default only whether each module is
installed (``importlib.util.find_spec``, nothing imported), with ``check="import"`` by importing it.

A plugin whose entry-point module fails to import, or that is not a ``surgapp.plugin.Plugin`` subclass, is
reported in ``Catalog.errors``; one that loaded but whose requirements fail stays listed in ``plugins`` and
is marked in ``Catalog.broken``, both with the reason.  The others always load.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import importlib.util
import time
from dataclasses import dataclass, field
from typing import Iterable, Literal

from surgapp.errors import ConfigError
from surgapp.plugin.contract import ENTRY_POINT_GROUP, Plugin
from surgapp.validation import nearest

#: an entry-point module slower to import than this is named by ``surgapp plugins`` (it is not light)
SLOW_IMPORT_S = 0.5

Check = Literal["spec", "import", "none"]


@dataclass(frozen=True)
class Catalog:
    """The plugins found (name -> Plugin subclass), those that failed to load and those marked broken."""

    plugins: dict[str, type[Plugin]] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    #: every registered name, loaded or not (``discover(only=...)`` loads a subset)
    registered: tuple[str, ...] = ()
    #: listed plugins whose ``requires`` are missing or fail to import: name -> reason
    broken: dict[str, str] = field(default_factory=dict)
    #: seconds each entry-point module took to load (a light module takes milliseconds)
    load_s: dict[str, float] = field(default_factory=dict)

    def get(self, name: str) -> type[Plugin]:
        """The plugin class for ``name``; ConfigError listing the available ones (and why ``name`` failed)."""
        known = sorted(set(self.plugins) | set(self.registered) - set(self.errors))
        available = ", ".join(known) or "none"
        if name in self.broken:
            raise ConfigError(f"plugin {name!r} is broken: {self.broken[name]}")
        if name in self.plugins:
            return self.plugins[name]
        if name in self.errors:
            raise ConfigError(f"plugin {name!r} failed to load: {self.errors[name]}; available plugins: {available}")
        raise ConfigError(f"unknown plugin {name!r}{nearest(name, known)}; available plugins: {available}")

    @classmethod
    def of(cls, *plugin_classes: type[Plugin]) -> "Catalog":
        """A catalog of given classes (tests, embedding) without entry points."""
        return cls({p.name: p for p in plugin_classes}, {})


def discover(group: str = ENTRY_POINT_GROUP, *, only: Iterable[str] | None = None,
             check: Check = "spec") -> Catalog:
    """Load every entry point of ``group`` (or just those named in ``only``); never raises for a broken plugin.

    ``only`` keeps ``surgapp run`` from importing every installed plugin to start one.  ``check`` says how
    ``Plugin.requires`` is checked: "spec" (installed?), "import" (imports cleanly?) or "none".
    """
    plugins: dict[str, type[Plugin]] = {}
    errors: dict[str, str] = {}
    broken: dict[str, str] = {}
    load_s: dict[str, float] = {}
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
                broken.pop(ep.name, None)
            continue
        seen[ep.name] = ep.value
        t0 = time.perf_counter()
        try:
            obj = ep.load()
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - any import-time failure (even sys.exit) is reported
            errors[ep.name] = f"cannot import {ep.value}: {type(exc).__name__}: {exc}"
            continue
        finally:
            load_s[ep.name] = time.perf_counter() - t0
        reason = _check(ep.name, obj)
        if reason:
            errors[ep.name] = f"{ep.value}: {reason}"
            continue
        plugins[ep.name] = obj
        reason = requirement_problem(obj, check)
        if reason:
            broken[ep.name] = reason
    return Catalog(plugins, errors, tuple(sorted({ep.name for ep in eps})), broken, load_s)


def requirement_problem(cls: type[Plugin], check: Check = "spec") -> str:
    """Why ``cls.requires`` cannot be met ("" when it can): a module not installed, or (``check="import"``)
    one that fails to import, with the exception."""
    if check == "none":
        return ""
    for module in getattr(cls, "requires", ()) or ():
        if check == "import":
            try:
                importlib.import_module(module)
            except (Exception, SystemExit) as exc:  # noqa: BLE001 - whatever the module raises is the reason
                return f"its run() needs {module}, which fails to import: {type(exc).__name__}: {exc}"
            continue
        try:
            found = importlib.util.find_spec(module) is not None  # imports parent packages, not the module
        except ModuleNotFoundError:
            found = False
        except Exception as exc:  # noqa: BLE001 - a parent package that fails to import
            return f"its run() needs {module}, which fails to import: {type(exc).__name__}: {exc}"
        if not found:
            return f"its run() needs {module}, which is not installed; install it (pip install ...) and retry"
    return ""


def _check(name: str, obj: object) -> str:
    if not (isinstance(obj, type) and issubclass(obj, Plugin)):
        return f"is {type(obj).__name__} {obj!r}, not a subclass of surgapp.plugin.Plugin"
    if obj.name != name:
        return f"its name attribute is {obj.name!r} but it is registered as {name!r}; make them equal"
    if obj.run is Plugin.run:
        return "does not implement run(ctx, config)"
    return ""
