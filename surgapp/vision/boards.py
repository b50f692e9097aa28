"""Board definitions, one spec for every planar target: ArUco single markers, ArUco grid boards, ChArUco
boards, chessboards and asymmetric circle grids, parsed from one TOML form and used by detection,
calibration, the simulation's textures and the printable sheets.

One board is a table::

    {kind = "charuco", cols = 5, rows = 7, square_length_m = 0.04, marker_length_m = 0.02,
     dictionary = "DICT_6X6_250", legacy = false}           # cols x rows SQUARES
    {kind = "chessboard", cols = 9, rows = 6, square_length_m = 0.025}   # cols x rows INNER corners
    {kind = "grid", cols = 4, rows = 3, marker_length_m = 0.04, separation_m = 0.01, first_id = 20}
    {kind = "aruco", marker_length_m = 0.05, first_id = 7}             # one marker, id first_id
    {kind = "circles", cols = 4, rows = 11, square_length_m = 0.02, marker_length_m = 0.015}
        # OpenCV's asymmetric grid: circle (i, j) at ((2 j + i % 2) s, i s), diameter marker_length_m

A session's list of boards (``[[params.boards]]``, each with a ``name``) goes through ``parse_boards``.

Board frame (OpenCV's): origin at the board's top-left outer corner, x to the right, y *down*, z into the
board (for circles: the corner of the circles' bounding box).  Marker ids run row by row from ``first_id``.
``object_points()`` lists every point a detection can return, in the order ``detect_board``'s point ids
index: chessboard and ChArUco inner corners row by row, a grid's marker corners (TL, TR, BR, BL) marker by
marker, circle centres row by row.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.validation import nearest

KINDS = ("aruco", "grid", "charuco", "chessboard", "circles")
#: What the markers plugin detects (the ArUco kinds that form a board).
MARKER_BOARD_KINDS = ("grid", "charuco")
DICTIONARIES = tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))
DEFAULT_DICTIONARY = "DICT_6X6_250"
_KEYS = {
    "aruco": {"name", "kind", "marker_length_m", "first_id", "dictionary"},
    "grid": {"name", "kind", "cols", "rows", "marker_length_m", "separation_m", "first_id", "dictionary"},
    "charuco": {"name", "kind", "cols", "rows", "square_length_m", "marker_length_m", "first_id", "legacy",
                "dictionary"},
    "chessboard": {"name", "kind", "cols", "rows", "square_length_m"},
    "circles": {"name", "kind", "cols", "rows", "square_length_m", "marker_length_m"},
}
#: The quiet zone ``render`` leaves around a board by default, in units of its module (marker or square).
_MARGIN = {"aruco": 0.25, "grid": 0.25, "charuco": 0.5, "chessboard": 1.0, "circles": 1.0}
MAX_COUNT = 200  # cols, rows: a 200 x 200 board is already far beyond any print
MAX_LENGTH_M = 2.0


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """``cv2.aruco.getPredefinedDictionary`` by name (``DICT_4X4_50``); ConfigError with the nearest name."""
    if name not in DICTIONARIES:
        raise ConfigError(f"unknown ArUco dictionary {name!r}{nearest(str(name), list(DICTIONARIES))}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass(frozen=True)
class BoardSpec:
    """The geometry of one board (lengths in metres; see the module docstring for cols/rows per kind)."""

    name: str
    kind: str  # one of KINDS
    cols: int
    rows: int
    marker_length: float = 0.0  # marker side (aruco, grid, charuco); circle diameter (circles)
    square_length: float = 0.0  # charuco, chessboard; the circle grid's spacing s (circles)
    separation: float = 0.0  # grid
    first_id: int = 0
    legacy: bool = False  # charuco boards from OpenCV < 4.6 / calib.io with an even row count
    dictionary: str = ""  # ArUco dictionary name; "" = the one the caller passes (a session's params.dictionary)

    @property
    def uses_markers(self) -> bool:
        return self.kind in ("aruco", "grid", "charuco")

    @property
    def n_markers(self) -> int:
        return {"aruco": 1, "grid": self.cols * self.rows, "charuco": (self.cols * self.rows) // 2}.get(self.kind, 0)

    @property
    def ids(self) -> np.ndarray:
        """The ArUco marker ids on the board (empty for chessboards and circle grids)."""
        return np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)

    @property
    def extent(self) -> tuple[float, float]:
        """Board width and height (m) in its own frame, without the quiet zone."""
        k, s, L = self.kind, self.square_length, self.marker_length
        if k == "charuco":
            return self.cols * s, self.rows * s
        if k == "chessboard":
            return (self.cols + 1) * s, (self.rows + 1) * s
        if k == "circles":
            return (2 * (self.cols - 1) + 1) * s + L, (self.rows - 1) * s + L
        if k == "aruco":
            return L, L
        return self.cols * L + (self.cols - 1) * self.separation, self.rows * L + (self.rows - 1) * self.separation

    @property
    def module_length(self) -> float:
        """The length that sets the board's scale: the square (charuco, chessboard, circles) or the marker."""
        return self.square_length if self.kind in ("charuco", "chessboard", "circles") else self.marker_length

    def object_points(self) -> np.ndarray:
        """Every detectable point (N, 3) in the board frame (m), in point-id order (module docstring); a fresh
        copy each call of one array made per spec (every detected view needs it)."""
        return _object_points(self).copy()

    def cv_dictionary(self, dictionary: cv2.aruco.Dictionary | str | None = None) -> cv2.aruco.Dictionary:
        """The board's ArUco dictionary (``dictionary`` when given, else the spec's own)."""
        if isinstance(dictionary, cv2.aruco.Dictionary):
            return dictionary
        name = dictionary or self.dictionary
        if not name:
            raise ValueError(f"board {self.name!r} names no ArUco dictionary; pass one")
        return aruco_dictionary(name)

    def cv_board(self, dictionary: cv2.aruco.Dictionary | str | None = None) -> cv2.aruco.Board:
        """The OpenCV board object (aruco kinds only; a single marker is a one-marker GridBoard)."""
        if not self.uses_markers:
            raise ValueError(f"a {self.kind} board has no ArUco markers, hence no cv2.aruco board")
        d = self.cv_dictionary(dictionary)
        if self.kind == "charuco":
            board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_length, self.marker_length, d, self.ids)
            board.setLegacyPattern(self.legacy)
            return board
        if self.kind == "aruco":  # one marker: a 1x1 grid (OpenCV wants a separation > 0; it plays no part)
            return cv2.aruco.GridBoard((1, 1), self.marker_length, self.marker_length, d, self.ids)
        return cv2.aruco.GridBoard((self.cols, self.rows), self.marker_length, self.separation, d, self.ids)

    def make(self, dictionary: cv2.aruco.Dictionary | str | None = None) -> cv2.aruco.Board:
        """``cv_board`` (the older name)."""
        return self.cv_board(dictionary)

    def render(self, px_per_m: float, margin_m: float | None = None,
               dictionary: cv2.aruco.Dictionary | str | None = None) -> np.ndarray:
        """The board as a grey uint8 image at ``px_per_m``, with a white quiet zone of ``margin_m`` (default: a
        quarter marker for ArUco kinds, half a square for ChArUco, a square for chessboards and circle grids).

        Board point (x, y) lies at pixel ``(margin_px + x px_per_m - 0.5, margin_px + y px_per_m - 0.5)``
        (pixel centres at integers).  ArUco kinds are drawn by OpenCV, which needs whole pixels per marker,
        square and gap: ValueError names the nearest ``px_per_m`` that gives them.
        """
        margin = _MARGIN[self.kind] * self.module_length if margin_m is None else float(margin_m)
        m = _whole_px(margin, px_per_m, "margin", self)
        w, h = self.extent
        if self.kind == "chessboard":
            return _chessboard_image(self.cols + 1, self.rows + 1, _whole_px(self.square_length, px_per_m,
                                                                               "square", self), m)
        if self.kind == "circles":
            return _circles_image(self, px_per_m, m)
        if self.kind == "charuco":
            _whole_px(self.square_length, px_per_m, "square", self)
        else:
            _whole_px(self.marker_length, px_per_m, "marker", self)
            if self.kind == "grid":
                _whole_px(self.separation, px_per_m, "separation", self)
        size = (round(w * px_per_m) + 2 * m, round(h * px_per_m) + 2 * m)
        return self.cv_board(dictionary).generateImage(size, marginSize=m, borderBits=1)

    def T_centred_board(self) -> np.ndarray:
        """``T_centred_board``: board frame -> a frame at the board centre with x right, y up, z out of the face.

        That centred frame is the one a printed target's picture has (and the simulation's target frame),
        so ground truth for a board is ``T_world_target @ T_centred_board``.
        """
        w, h = self.extent
        return np.array([[1.0, 0.0, 0.0, -w / 2], [0.0, -1.0, 0.0, h / 2], [0.0, 0.0, -1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])

    def to_table(self) -> dict:
        """The TOML table form (what ``parse_board`` reads); a calibration file stores it as its ``board``."""
        out: dict[str, Any] = {"name": self.name, "kind": self.kind}
        if self.kind != "aruco":
            out.update(cols=self.cols, rows=self.rows)
        if self.kind in ("charuco", "chessboard", "circles"):
            out["square_length_m"] = self.square_length
        if self.kind != "chessboard":
            out["marker_length_m"] = self.marker_length
        if self.kind == "grid":
            out["separation_m"] = self.separation
        if self.uses_markers:
            out["first_id"] = self.first_id
            if self.dictionary:
                out["dictionary"] = self.dictionary
        if self.kind == "charuco":
            out["legacy"] = self.legacy
        return out


@functools.lru_cache(maxsize=64)
def _object_points(spec: BoardSpec) -> np.ndarray:
    k, s, L = spec.kind, spec.square_length, spec.marker_length
    if k in ("charuco", "chessboard"):
        nc, nr = (spec.cols - 1, spec.rows - 1) if k == "charuco" else (spec.cols, spec.rows)
        i, j = np.meshgrid(np.arange(1, nc + 1), np.arange(1, nr + 1))
        return np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=1).astype(np.float64)
    if k == "circles":
        i, j = np.meshgrid(np.arange(spec.rows), np.arange(spec.cols), indexing="ij")
        x = (2 * j + i % 2).ravel() * s + L / 2
        y = i.ravel() * s + L / 2
        return np.stack([x, y, np.zeros(x.size)], axis=1).astype(np.float64)
    pitch = L + spec.separation
    cols = 1 if k == "aruco" else spec.cols
    n = spec.n_markers
    x0, y0 = (np.arange(n) % cols) * pitch, (np.arange(n) // cols) * pitch
    quad = np.array([[0.0, 0.0], [L, 0.0], [L, L], [0.0, L]])
    xy = np.stack([x0, y0], axis=1)[:, None, :] + quad[None, :, :]
    return np.column_stack([xy.reshape(-1, 2), np.zeros(4 * n)]).astype(np.float64)


def parse_board(table: dict, where: str, *, default_dictionary: str = DEFAULT_DICTIONARY,
                kinds: tuple[str, ...] = KINDS) -> BoardSpec:
    """One board from its TOML table; ConfigError naming ``where`` and the bad key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table with kind, cols, rows and the lengths, got {table!r}")
    kind = table.get("kind")
    if kind not in kinds:
        raise ConfigError(f"{where}.kind: {kind!r} is not one of {', '.join(kinds)}{nearest(str(kind), list(kinds))}")
    for key in table:
        if key not in _KEYS[kind]:
            raise ConfigError(f"{where}.{key}: unknown key for a {kind} board{nearest(key, sorted(_KEYS[kind]))}; "
                              f"valid: {', '.join(sorted(_KEYS[kind]))}")
    name = table.get("name", "board")
    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"{where}.name: use letters, digits, '_' or '-' (it names the frame board_<name>)")
    dictionary = ""
    if kind in ("aruco", "grid", "charuco"):
        dictionary = table.get("dictionary", default_dictionary)
        if dictionary and dictionary not in DICTIONARIES:
            raise ConfigError(f"{where}.dictionary: unknown ArUco dictionary {dictionary!r}"
                              f"{nearest(str(dictionary), list(DICTIONARIES))}")
    single = kind == "aruco"
    spec = BoardSpec(
        name=name, kind=kind,
        cols=1 if single else _int(table, "cols", where, 3 if kind == "chessboard" else 2),
        rows=1 if single else _int(table, "rows", where, 3 if kind == "chessboard" else 2),
        marker_length=0.0 if kind == "chessboard" else _length(table, "marker_length_m", where,
                                                               default=None if kind != "circles" else "auto"),
        square_length=_length(table, "square_length_m", where) if kind in ("charuco", "chessboard", "circles") else 0.0,
        separation=_length(table, "separation_m", where, allow_zero=True) if kind == "grid" else 0.0,
        first_id=_int(table, "first_id", where, 0, default=0) if kind in ("aruco", "grid", "charuco") else 0,
        legacy=_bool(table, "legacy", where), dictionary=dictionary)
    if kind == "circles" and spec.marker_length == 0.0:
        spec = BoardSpec(**{**spec.__dict__, "marker_length": 0.5 * spec.square_length})
    _check_geometry(spec, where)
    if dictionary:
        _check_ids(spec, aruco_dictionary(dictionary), where)
    return spec


def parse_boards(value: Any, dictionary: cv2.aruco.Dictionary | str | None = None, *,
                 kinds: tuple[str, ...] = MARKER_BOARD_KINDS, where: str = "params.boards") -> tuple[BoardSpec, ...]:
    """Board specs from a list of tables (``[[params.boards]]``, each with a ``name``); ConfigError naming the bad key.

    ``dictionary`` is the session's (a name or a cv2 dictionary): boards without their own use it.
    """
    if not isinstance(value, list):
        raise ConfigError(f"{where}: expected a list of tables ([[{where}]])")
    default = dictionary if isinstance(dictionary, str) else ""
    specs, names = [], set()
    for i, table in enumerate(value):
        here = f"{where}[{i}]"
        if isinstance(table, dict) and "name" not in table:
            table = {**table, "name": f"board{i}"}
        spec = parse_board(table, here, default_dictionary=default, kinds=kinds)
        if spec.name in names:
            raise ConfigError(f"{here}.name: two boards are called {spec.name!r}")
        names.add(spec.name)
        if isinstance(dictionary, cv2.aruco.Dictionary) and not spec.dictionary:
            _check_ids(spec, dictionary, here)
        specs.append(spec)
    _check_disjoint(specs, where)
    return tuple(specs)


def _check_geometry(spec: BoardSpec, where: str) -> None:
    if spec.kind == "charuco" and not spec.marker_length < spec.square_length:
        raise ConfigError(f"{where}: marker_length_m ({spec.marker_length}) must be smaller than "
                          f"square_length_m ({spec.square_length})")
    if spec.kind == "circles" and not spec.marker_length < math.sqrt(2) * spec.square_length:
        raise ConfigError(f"{where}: marker_length_m (the circle diameter, {spec.marker_length}) must be smaller "
                          f"than sqrt(2) x square_length_m ({math.sqrt(2) * spec.square_length:.4g}) or circles touch")
    if max(spec.extent) > MAX_LENGTH_M:
        raise ConfigError(f"{where}: the board is {spec.extent[0]:.3g} x {spec.extent[1]:.3g} m, larger than any "
                          f"printable board; lengths are in metres")


def _check_ids(spec: BoardSpec, dictionary: cv2.aruco.Dictionary, where: str) -> None:
    n = dictionary.bytesList.shape[0]
    if spec.n_markers and spec.ids[-1] >= n:
        raise ConfigError(f"{where}: the board needs ids {spec.ids[0]}..{spec.ids[-1]} but the dictionary has "
                          f"only {n} markers; lower first_id or use a larger dictionary")


def _check_disjoint(specs: list[BoardSpec], where: str) -> None:
    for i, a in enumerate(specs):
        for b in specs[i + 1:]:
            if np.intersect1d(a.ids, b.ids).size and (a.dictionary or "") == (b.dictionary or ""):
                raise ConfigError(f"{where}: boards {a.name!r} and {b.name!r} share marker ids; "
                                  f"give one a different first_id")


def _int(table: dict, key: str, where: str, minimum: int, default: int | None = None) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum or value > 10 ** 6:
        raise ConfigError(f"{where}.{key}: expected an integer >= {minimum}, got {value!r}")
    if key in ("cols", "rows") and value > MAX_COUNT:
        raise ConfigError(f"{where}.{key}: {value} is more than any printable board has (at most {MAX_COUNT})")
    return value


def _bool(table: dict, key: str, where: str) -> bool:
    value = table.get(key, False)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}.{key}: expected true or false, got {value!r}")
    return value


def _length(table: dict, key: str, where: str, allow_zero: bool = False, default: Any = None) -> float:
    if default == "auto" and key not in table:
        return 0.0
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or \
            (value == 0 and not allow_zero):
        raise ConfigError(f"{where}.{key}: expected a length in metres > 0, got {value!r}")
    if value > MAX_LENGTH_M:
        raise ConfigError(f"{where}.{key}: {value} m is larger than any printable board; lengths are in metres")
    return float(value)


def _whole_px(length: float, px_per_m: float, what: str, spec: BoardSpec) -> int:
    px = length * px_per_m
    if abs(px - round(px)) > 1e-6 * max(1.0, px):
        unit = spec.module_length
        better = round(unit * px_per_m) / unit
        raise ValueError(f"board {spec.name!r}: the {what} is {px:.4f} px at {px_per_m:g} px/m; rendering needs "
                         f"whole pixels (try px_per_m = {better:g})")
    return int(round(px))


def _chessboard_image(squares_x: int, squares_y: int, square_px: int, margin_px: int) -> np.ndarray:
    """Black top-left square, alternating; a white quiet zone of ``margin_px``."""
    s = square_px
    ij = (np.indices((squares_y * s, squares_x * s)) // s).sum(axis=0) % 2
    board = np.where(ij == 0, 0, 255).astype(np.uint8)
    return cv2.copyMakeBorder(board, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)


def _circles_image(spec: BoardSpec, px_per_m: float, margin_px: int, supersample: int = 8) -> np.ndarray:
    """Black circles on white, drawn supersampled and area-averaged so their centres are unbiased."""
    w, h = spec.extent
    size = (round(w * px_per_m) + 2 * margin_px, round(h * px_per_m) + 2 * margin_px)
    n = supersample
    hi = np.full((size[1] * n, size[0] * n), 255, np.uint8)
    shift = 4  # cv2.circle's fixed-point bits
    for x, y, _ in spec.object_points():
        u = (margin_px + x * px_per_m) * n - 0.5
        v = (margin_px + y * px_per_m) * n - 0.5
        cv2.circle(hi, (round(u * 2 ** shift), round(v * 2 ** shift)), round(spec.marker_length / 2 * px_per_m * n
                                                                               * 2 ** shift), 0, -1, cv2.LINE_AA,
                   shift)
    return cv2.resize(hi, size, interpolation=cv2.INTER_AREA)
