"""The plugin's parameter form (built from ``Plugin.params``) and the device backend choice per role.

Every field is validated as it is edited with the plugin's own ``Param.validate``, and its error is
shown right under the field; the Run button stays disabled while any field is invalid.
"""

from __future__ import annotations

import importlib
import re
import tomllib
from functools import lru_cache
from typing import Any

import tomli_w
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QFormLayout, QLabel, QLineEdit, QVBoxLayout, QWidget)

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_value(value: Any) -> str:
    """``value`` as an inline TOML literal (``--set key=VALUE``); tables and arrays of tables stay inline."""
    if isinstance(value, dict):
        items = ", ".join(f"{k if _BARE_KEY.match(str(k)) else toml_value(str(k))} = {toml_value(v)}"
                          for k, v in value.items())
        return "{ " + items + " }" if items else "{}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def parse_text(param: Param, text: str) -> Any:
    """The typed value a user typed for ``param``; ConfigError saying what was expected."""
    key = f"params.{param.name}"
    t = text.strip()
    if param.type is int:
        try:
            return int(t)
        except ValueError:
            raise ConfigError(f"{key}: expected an integer, got {text!r}") from None
    if param.type is float:
        try:
            return float(t)
        except ValueError:
            raise ConfigError(f"{key}: expected a number, got {text!r}") from None
    if param.type in (list, dict):
        try:
            return tomllib.loads(f"v = {t}")["v"]
        except tomllib.TOMLDecodeError:
            example = "[1, 2]" if param.type is list else "{ a = 1 }"
            raise ConfigError(f"{key}: expected a TOML {'array' if param.type is list else 'inline table'} "
                              f"such as {example}, got {text!r}") from None
    return text


def display_text(value: Any) -> str:
    if isinstance(value, (list, dict)):
        return toml_value(value)
    return "" if value is None else str(value)


class ParamField(QWidget):
    """One parameter: its editor and the error line under it."""

    changed = Signal()

    def __init__(self, param: Param, value: Any, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.param = param
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(2)
        tip = param.help + (f"  [{param.unit}]" if param.unit else "")
        rng = []
        if param.min is not None:
            rng.append(f"min {param.min:g}")
        if param.max is not None:
            rng.append(f"max {param.max:g}")
        if rng:
            tip += f"  ({', '.join(rng)})"
        if param.type is bool:
            self.editor: QWidget = QCheckBox()
            self.editor.setChecked(bool(value))
            self.editor.toggled.connect(self._on_edit)
        elif param.choices is not None and param.type is not list:
            self.editor = QComboBox()
            for c in param.choices:
                self.editor.addItem(str(c), c)
            idx = max(0, list(param.choices).index(value) if value in param.choices else 0)
            self.editor.setCurrentIndex(idx)
            self.editor.currentIndexChanged.connect(self._on_edit)
        else:
            self.editor = QLineEdit(display_text(value))
            self.editor.setPlaceholderText(display_text(param.default))
            self.editor.textChanged.connect(self._on_edit)
        self.editor.setObjectName(f"param_{param.name}")
        self.editor.setToolTip(tip.strip())
        self.error = QLabel("")
        self.error.setObjectName("fieldError")
        self.error.setWordWrap(True)
        self.error.setVisible(False)
        lay.addWidget(self.editor)
        lay.addWidget(self.error)
        self._value: Any = value
        self._message = ""
        self._on_edit()

    def _raw(self) -> Any:
        if isinstance(self.editor, QCheckBox):
            return self.editor.isChecked()
        if isinstance(self.editor, QComboBox):
            return self.editor.currentData()
        return parse_text(self.param, self.editor.text())

    def _on_edit(self, *_: Any) -> None:
        try:
            self._value = self.param.validate(self._raw())
            self._message = ""
        except ConfigError as exc:
            self._message = str(exc).removeprefix(f"params.{self.param.name}: ")
        self.error.setText(self._message)
        self.error.setVisible(bool(self._message))
        self.editor.setProperty("invalid", bool(self._message))
        self.editor.style().unpolish(self.editor)
        self.editor.style().polish(self.editor)
        self.changed.emit()

    @property
    def message(self) -> str:
        return self._message

    @property
    def value(self) -> Any:
        return self._value


class ParamsForm(QWidget):
    """A form for a plugin's Param schema with per-field validation."""

    changed = Signal()

    def __init__(self, params: tuple[Param, ...], values: dict, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.fields: dict[str, ParamField] = {}
        form = QFormLayout(self)
        form.setLabelAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignTop)
        form.setFieldGrowthPolicy(QFormLayout.FieldGrowthPolicy.AllNonFixedFieldsGrow)
        form.setContentsMargins(4, 4, 4, 4)
        for p in params:
            f = ParamField(p, values.get(p.name, p.default), self)
            f.changed.connect(self.changed)
            label = QLabel(p.name + (f" [{p.unit}]" if p.unit else ""))
            label.setToolTip(p.help)
            form.addRow(label, f)
            self.fields[p.name] = f
        if not params:
            form.addRow(QLabel("this plugin has no parameters"))

    def errors(self) -> dict[str, str]:
        return {n: f.message for n, f in self.fields.items() if f.message}

    def values(self) -> dict:
        return {n: f.value for n, f in self.fields.items()}

    def overrides(self, base: dict) -> list[str]:
        """``params.NAME=VALUE`` for every field that differs from ``base`` (the session's resolved params)."""
        out = []
        for name, f in self.fields.items():
            if not f.message and f.value != base.get(name):
                out.append(f"params.{name}={toml_value(f.value)}")
        return out


@lru_cache(maxsize=None)
def backend_available(target: str) -> str:
    """'' when a backend's module imports here, else why not (shown as a disabled choice)."""
    module = target.split(":")[0]
    try:
        importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001 - a missing driver or SDK makes a backend unavailable
        return f"{type(exc).__name__}: {exc}"
    return ""


class DevicesForm(QWidget):
    """A backend combo box per device role of the plugin; unavailable backends are listed but disabled."""

    changed = Signal()

    def __init__(self, roles: tuple[DeviceRole, ...], devices: dict[str, dict], parent: QWidget | None = None) -> None:
        super().__init__(parent)
        from surgapp.devices.factory import BACKENDS
        self.roles = roles
        self.session_devices = devices
        self.combos: dict[str, QComboBox] = {}
        form = QFormLayout(self)
        form.setContentsMargins(4, 4, 4, 4)
        for role in roles:
            combo = QComboBox()
            combo.setObjectName(f"device_{role.role}")
            backends = BACKENDS.get(role.kind, {})
            current = devices.get(role.role, {}).get("backend")
            if role.optional:
                combo.addItem("(none)", None)
            for name, target in sorted(backends.items()):
                why = backend_available(target)
                combo.addItem(name + ("" if not why else "  (unavailable)"), name)
                if why:
                    item = combo.model().item(combo.count() - 1)
                    item.setEnabled(False)
                    item.setToolTip(why)
            idx = combo.findData(current)
            combo.setCurrentIndex(idx if idx >= 0 else 0)
            combo.setToolTip(role.help or f"{role.kind} backend for the {role.role!r} role")
            combo.currentIndexChanged.connect(self.changed)
            form.addRow(QLabel(f"{role.role} ({role.kind})"), combo)
            self.combos[role.role] = combo
        if not roles:
            form.addRow(QLabel("no devices"))

    def overrides(self) -> list[str]:
        """A whole-table override for each role whose backend the user changed (the new backend's defaults)."""
        out = []
        for role, combo in self.combos.items():
            chosen = combo.currentData()
            if chosen is not None and chosen != self.session_devices.get(role, {}).get("backend"):
                out.append(f"devices.{role}={{ backend = {toml_value(chosen)} }}")
        return out
