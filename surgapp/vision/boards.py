"""Board definitions (ArUco grids and ChArUco boards), parsed from a session's tables; shared by every plugin.

A session lists boards as tables::

    [[params.boards]]
    name = "calib"; kind = "charuco"; cols = 7; rows = 5; square_length_m = 0.03; marker_length_m = 0.021
    [[params.boards]]
    name = "grid"; kind = "grid"; cols = 4; rows = 3; marker_length_m = 0.04; separation_m = 0.01; first_id = 20

Board frame (OpenCV's): origin at the board's top-left outer corner, x to the right, y *down*, z into the
board.  Marker ids run row by row from ``first_id``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.validation import nearest

KINDS = ("grid", "charuco")
_KEYS = {
    "grid": {"name", "kind", "cols", "rows", "marker_length_m", "separation_m", "first_id"},
    "charuco": {"name", "kind", "cols", "rows", "square_length_m", "marker_length_m", "first_id", "legacy"},
}


@dataclass(frozen=True)
class BoardSpec:
    """The geometry of one board (lengths in metres)."""

    name: str
    kind: str  # "grid" | "charuco"
    cols: int
    rows: int
    marker_length: float
    square_length: float = 0.0  # charuco
    separation: float = 0.0  # grid
    first_id: int = 0
    legacy: bool = False  # charuco boards from OpenCV < 4.6 / calib.io with an even row count

    @property
    def n_markers(self) -> int:
        return self.cols * self.rows if self.kind == "grid" else (self.cols * self.rows) // 2

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)

    @property
    def extent(self) -> tuple[float, float]:
        """Board width and height (m) in its own frame."""
        if self.kind == "charuco":
            return self.cols * self.square_length, self.rows * self.square_length
        return (self.cols * self.marker_length + (self.cols - 1) * self.separation,
                self.rows * self.marker_length + (self.rows - 1) * self.separation)

    def make(self, dictionary: cv2.aruco.Dictionary) -> cv2.aruco.Board:
        """The OpenCV board object."""
        if self.kind == "charuco":
            board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_length, self.marker_length,
                                           dictionary, self.ids)
            board.setLegacyPattern(self.legacy)
            return board
        return cv2.aruco.GridBoard((self.cols, self.rows), self.marker_length, self.separation, dictionary, self.ids)

    def T_centred_board(self) -> np.ndarray:
        """``T_centred_board``: board frame -> a frame at the board centre with x right, y up, z out of the face.

        That centred frame is the one a printed target's picture has (and the simulation's target frame),
        so ground truth for a board is ``T_world_target @ T_centred_board``.
        """
        w, h = self.extent
        return np.array([[1.0, 0.0, 0.0, -w / 2], [0.0, -1.0, 0.0, h / 2], [0.0, 0.0, -1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])


def parse_boards(value: Any, dictionary: cv2.aruco.Dictionary | None = None) -> tuple[BoardSpec, ...]:
    """Board specs from the ``boards`` parameter (a list of tables); ConfigError naming the bad key."""
    if not isinstance(value, list):
        raise ConfigError("params.boards: expected a list of tables ([[params.boards]])")
    specs, names = [], set()
    for i, table in enumerate(value):
        where = f"params.boards[{i}]"
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: expected a table with name, kind, cols, rows and the lengths")
        kind = table.get("kind")
        if kind not in KINDS:
            raise ConfigError(f"{where}.kind: {kind!r} is not one of {', '.join(KINDS)}{nearest(str(kind), list(KINDS))}")
        for key in table:
            if key not in _KEYS[kind]:
                raise ConfigError(f"{where}.{key}: unknown key for a {kind} board{nearest(key, sorted(_KEYS[kind]))}; "
                                  f"valid: {', '.join(sorted(_KEYS[kind]))}")
        name = table.get("name", f"board{i}")
        if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"{where}.name: use letters, digits, '_' or '-' (it names the frame board_<name>)")
        if name in names:
            raise ConfigError(f"{where}.name: two boards are called {name!r}")
        names.add(name)
        spec = BoardSpec(
            name=name, kind=kind, cols=_int(table, "cols", where, 2), rows=_int(table, "rows", where, 2),
            marker_length=_length(table, "marker_length_m", where),
            square_length=_length(table, "square_length_m", where) if kind == "charuco" else 0.0,
            separation=_length(table, "separation_m", where, allow_zero=True) if kind == "grid" else 0.0,
            first_id=_int(table, "first_id", where, 0, default=0), legacy=_bool(table, "legacy", where))
        if kind == "charuco" and not spec.marker_length < spec.square_length:
            raise ConfigError(f"{where}: marker_length_m ({spec.marker_length}) must be smaller than "
                              f"square_length_m ({spec.square_length})")
        if dictionary is not None and spec.ids[-1] >= dictionary.bytesList.shape[0]:
            raise ConfigError(f"{where}: the board needs ids {spec.ids[0]}..{spec.ids[-1]} but the dictionary has "
                              f"only {dictionary.bytesList.shape[0]} markers; lower first_id or use a larger dictionary")
        specs.append(spec)
    _check_disjoint(specs)
    return tuple(specs)


def _check_disjoint(specs: list[BoardSpec]) -> None:
    for i, a in enumerate(specs):
        for b in specs[i + 1:]:
            if np.intersect1d(a.ids, b.ids).size:
                raise ConfigError(f"params.boards: boards {a.name!r} and {b.name!r} share marker ids; "
                                  f"give one a different first_id")


def _int(table: dict, key: str, where: str, minimum: int, default: int | None = None) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where}.{key}: expected an integer >= {minimum}, got {value!r}")
    return value


def _bool(table: dict, key: str, where: str) -> bool:
    value = table.get(key, False)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}.{key}: expected true or false, got {value!r}")
    return value


def _length(table: dict, key: str, where: str, allow_zero: bool = False) -> float:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or \
            (value == 0 and not allow_zero):
        raise ConfigError(f"{where}.{key}: expected a length in metres > 0, got {value!r}")
    if value > 2.0:
        raise ConfigError(f"{where}.{key}: {value} m is larger than any printable board; lengths are in metres")
    return float(value)
