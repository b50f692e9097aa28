"""Validators for the simulation's session-file values: a ConfigError naming the key and what it expects.

Shared by the sim world, camera and tracker so that every bad value (a ragged or nested list, a string
where numbers belong, NaN/inf, a non-positive size) fails the same way instead of raising numpy's
ValueError/TypeError deep inside.  ``key`` is the full dotted path (``devices.camera.xyz``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from surgapp.errors import ConfigError


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def number(key: str, value: Any, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, integer: bool = False) -> float:
    """A finite number within [lo, hi] (``*_open``: strict bound); an int when ``integer``."""
    expect = f"{key}: expected a finite {'integer' if integer else 'number'}{_range(lo, hi, lo_open, hi_open)}, " \
             f"got {value!r}"
    if not _is_number(value):
        raise ConfigError(expect)
    v = float(value)
    if not math.isfinite(v) or (integer and not v.is_integer()) or \
            (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and (v >= hi if hi_open else v > hi)):
        raise ConfigError(expect)
    return int(v) if integer else v


def _range(lo, hi, lo_open, hi_open) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if lo is None:
        return f" {'<' if hi_open else '<='} {hi:g}"
    return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def vector(key: str, value: Any, n: int | tuple[int, ...] | None, *, positive: bool = False,
           nonneg: bool = False, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """A flat list of finite numbers of length ``n`` (an int, a tuple of allowed lengths, or None = any)."""
    lengths = (n,) if isinstance(n, int) else n
    shape = f"{' or '.join(map(str, lengths))} " if lengths else ""
    sign = "positive " if positive else "non-negative " if nonneg else ""
    bounds = f" in [{lo:g}, {hi:g}]" if lo is not None and hi is not None else ""
    expect = f"{key}: expected a list of {shape}finite {sign}numbers{bounds}, got {value!r}"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or not all(_is_number(x) for x in value):
        raise ConfigError(expect)
    v = np.asarray(value, dtype=float)
    if (lengths and v.size not in lengths) or not np.all(np.isfinite(v)) or (positive and np.any(v <= 0)) or \
            (nonneg and np.any(v < 0)) or (lo is not None and np.any(v < lo)) or (hi is not None and np.any(v > hi)):
        raise ConfigError(expect)
    return v


def matrix(key: str, value: Any, rows: int, cols: int) -> np.ndarray:
    """A rows x cols nested list of finite numbers."""
    expect = f"{key}: expected {rows} rows of {cols} finite numbers ([[...], ...]), got {value!r}"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != rows or \
            not all(isinstance(r, (list, tuple)) and len(r) == cols and all(_is_number(x) for x in r) for r in value):
        raise ConfigError(expect)
    m = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(m)):
        raise ConfigError(expect)
    return m


def boolean(key: str, value: Any) -> bool:
    """A true/false value (not a string or number that merely looks like one)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    return bool(value)


def name(key: str, value: Any) -> str:
    """A non-empty string (a registry frame or body name)."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{key}: expected a non-empty name, got {value!r}")
    return value


def names(key: str, value: Any) -> tuple[str, ...]:
    """A flat list of non-empty names."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(x, str) and x.strip() for x in value):
        raise ConfigError(f"{key}: expected a list of names like [\"panda\", \"table\"], got {value!r}")
    return tuple(value)


def camera_K(key: str, value: Any) -> np.ndarray:
    """A pinhole intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."""
    K = matrix(key, value, 3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]):
        raise ConfigError(f"{key}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {value!r}")
    return K
