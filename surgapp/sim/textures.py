"""Images for planar targets: files, scikit-image's packaged photos, generated ArUco/ChArUco/chessboards.

A source string names the image:

- a file path (any image OpenCV reads);
- ``"skimage:NAME"`` - a photo shipped inside scikit-image (``retina``, ``ihc``, ``brick``, ...);
- ``"aruco:DICT_4X4_50:ID"`` - one marker with a white margin of a quarter of its side;
- ``"charuco:COLSxROWS:DICT"`` (optionally ``:MARKER_RATIO``, default 0.7) - a ChArUco board with a
  white margin of half a square;
- ``"chessboard:COLSxROWS"`` - a chessboard of COLS x ROWS squares with a white margin of one square.

Generated boards are ``surgapp.vision.boards.BoardSpec`` renders (the spec in ``meta["board"]``, its points'
pixels in ``meta["corners_px"]``).  Every texture knows its *content unit* in pixels (the marker side, the square side, or the image
width) so a target can be sized by what a user measures on the print.  Widths and heights are
multiples of 4 (pybullet's EGL renderer shears rows that are not a multiple of 4 bytes).

Target frame (the frame of a textured plane): origin at the image centre, x to the image's right,
y to the image's *top*, z out of the printed face (OpenCV's ArUco marker convention).
``Texture.to_target`` maps image pixel coordinates (OpenCV convention, pixel centres at integers)
to target-frame metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.validation import nearest
from surgapp.vision.boards import MAX_COUNT, BoardSpec, aruco_dictionary

_MARKER_PX = 400  # marker side in the generated image
_SQUARE_PX = 100  # ChArUco / chessboard square side


@dataclass(frozen=True)
class Texture:
    """An RGB uint8 image (H, W, 3) and the side, in pixels, of its content unit."""

    image: np.ndarray
    unit_px: float
    kind: str  # "image", "aruco", "charuco", "chessboard"
    meta: dict

    @property
    def size_px(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])

    def metres_per_px(self, width_m: float) -> float:
        return width_m / self.image.shape[1]

    def to_target(self, uv: np.ndarray, width_m: float) -> np.ndarray:
        """Image pixel coordinates (N, 2) -> target-frame points (N, 3) for a target ``width_m`` wide."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        s = self.metres_per_px(width_m)
        w, h = self.size_px
        x = (uv[:, 0] + 0.5 - w / 2) * s
        y = (h / 2 - (uv[:, 1] + 0.5)) * s
        return np.column_stack([x, y, np.zeros(len(uv))])


def _multiple_of_4(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    w4, h4 = max(4, round(w / 4) * 4), max(4, round(h / 4) * 4)
    if (w4, h4) == (w, h):
        return img
    return cv2.resize(img, (w4, h4), interpolation=cv2.INTER_AREA)


def _rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, :3]


def _aruco(spec: str) -> Texture:
    parts = spec.split(":")
    if len(parts) != 3:
        raise ConfigError(f"texture {spec!r}: expected 'aruco:DICT_NAME:ID', e.g. 'aruco:DICT_4X4_50:7'")
    d = aruco_dictionary(parts[1])
    try:
        marker_id = int(parts[2])
    except ValueError:
        raise ConfigError(f"texture {spec!r}: marker id must be an integer") from None
    n = d.bytesList.shape[0]
    if not 0 <= marker_id < n:
        raise ConfigError(f"texture {spec!r}: id {marker_id} outside 0..{n - 1} of {parts[1]}")
    # In board units of one marker side; a margin of a quarter of it.
    board = BoardSpec(name="texture", kind="aruco", cols=1, rows=1, marker_length=1.0, first_id=marker_id,
                      dictionary=parts[1])
    return _board_texture(board, _MARKER_PX, 0.25, "aruco", {"dictionary": parts[1], "id": marker_id})


def _grid(spec: str, kind: str) -> tuple[int, int, list[str]]:
    parts = spec.split(":")
    try:
        cols, rows = (int(v) for v in parts[1].lower().split("x"))
    except (IndexError, ValueError):
        raise ConfigError(f"texture {spec!r}: expected '{kind}:COLSxROWS...', e.g. '{kind}:7x5'") from None
    if cols < 2 or rows < 2:
        raise ConfigError(f"texture {spec!r}: a {kind} needs at least 2x2 squares")
    if cols > MAX_COUNT or rows > MAX_COUNT:
        raise ConfigError(f"texture {spec!r}: at most {MAX_COUNT} squares a side")
    return cols, rows, parts[2:]


def _charuco(spec: str) -> Texture:
    cols, rows, rest = _grid(spec, "charuco")
    if not rest:
        raise ConfigError(f"texture {spec!r}: expected 'charuco:COLSxROWS:DICT_NAME[:MARKER_RATIO]'")
    aruco_dictionary(rest[0])
    try:
        ratio = float(rest[1]) if len(rest) > 1 else 0.7
    except ValueError:
        raise ConfigError(f"texture {spec!r}: marker ratio must be a number in (0.1, 1)") from None
    if not 0.1 < ratio < 1.0:
        raise ConfigError(f"texture {spec!r}: marker ratio must be in (0.1, 1), got {ratio}")
    board = BoardSpec(name="texture", kind="charuco", cols=cols, rows=rows, square_length=1.0, marker_length=ratio,
                      dictionary=rest[0])
    if board.ids[-1] >= aruco_dictionary(rest[0]).bytesList.shape[0]:
        raise ConfigError(f"texture {spec!r}: a {cols}x{rows} board needs {board.n_markers} markers, more than "
                          f"{rest[0]} has")
    return _board_texture(board, _SQUARE_PX, 0.5, "charuco",
                          {"dictionary": rest[0], "cols": cols, "rows": rows, "marker_ratio": ratio,
                           "margin_px": _SQUARE_PX // 2})


def _chessboard(spec: str) -> Texture:
    cols, rows, _ = _grid(spec, "chessboard")
    # COLS x ROWS squares: (COLS - 1) x (ROWS - 1) inner corners, the board spec's count.
    board = BoardSpec(name="texture", kind="chessboard", cols=cols - 1, rows=rows - 1, square_length=1.0)
    return _board_texture(board, _SQUARE_PX, 1.0, "chessboard", {"cols": cols, "rows": rows})


def _board_texture(board: BoardSpec, unit_px: int, margin: float, kind: str, meta: dict) -> Texture:
    """A board rendered at ``unit_px`` per board unit (marker or square side); ``corners_px`` are its
    detectable points in pixel coordinates (``BoardSpec.object_points`` order); ``board`` its table."""
    img = board.render(float(unit_px), margin_m=margin)
    corners = board.object_points()[:, :2] * unit_px + margin * unit_px - 0.5
    return Texture(_rgb(img), float(unit_px), kind, {**meta, "corners_px": corners, "board": board.to_table()})


def _skimage(spec: str) -> Texture:
    import skimage

    name = spec.split(":", 1)[1]
    folder = Path(skimage.__file__).parent / "data"
    files = {p.stem: p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif")}
    if name not in files:
        raise ConfigError(f"texture {spec!r}: no packaged scikit-image image {name!r}{nearest(name, sorted(files))}; "
                          f"available: {', '.join(sorted(files))}")
    return _file(str(files[name]))


def _file(path: str) -> Texture:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"texture {path!r}: file not found (give a path to an image, or 'skimage:NAME', "
                          f"'aruco:DICT:ID', 'charuco:COLSxROWS:DICT', 'chessboard:COLSxROWS')")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ConfigError(f"texture {path!r}: OpenCV cannot read this file as an image")
    img = _multiple_of_4(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return Texture(img, float(img.shape[1]), "image", {"path": str(p)})


def make_texture(source: str | np.ndarray) -> Texture:
    """The Texture for a source string (see the module docstring) or an RGB/gray uint8 array."""
    if isinstance(source, np.ndarray):
        img = _multiple_of_4(_rgb(np.asarray(source, dtype=np.uint8)))
        return Texture(img, float(img.shape[1]), "image", {})
    if not isinstance(source, str):
        raise ConfigError(f"texture source must be a string or an image array, got {type(source).__name__}")
    kind = source.split(":", 1)[0]
    generated = {"skimage": _skimage, "aruco": _aruco, "charuco": _charuco, "chessboard": _chessboard}
    if kind in generated and ":" in source:
        return generated[kind](source)
    return _file(source)
