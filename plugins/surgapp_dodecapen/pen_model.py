"""The pen model (paper 002, III-A): marker corners in the pen frame and the tip, as a JSON file.

A model is what tracking solves against: for each marker id its 4 corners (TL, TR, BR, BL, metres) in the
pen frame, and the tip point once pivot calibration found it.  The nominal model comes from the design
(a regular dodecahedron, ``surgapp.sim.pen``); object calibration replaces it by the measured one.

File format (JSON, written atomically, never silently overwritten)::

    {"format": "surgapp.dodecapen.model", "version": 1, "dictionary": "DICT_4X4_50", "marker_size_m": 0.02,
     "markers": [{"id": 0, "corners": [[x, y, z], [x, y, z], [x, y, z], [x, y, z]]}, ...],
     "tip": [x, y, z] or null, "source": "object calibration ...", "meta": {...}}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_json

FORMAT = "surgapp.dodecapen.model"
VERSION = 1
MIN_MARKERS = 2
#: a marker's measured side may differ from marker_size_m by this much before the file is refused
SIDE_TOLERANCE = 0.1
#: corners farther than this from their marker's plane make the file refused (m)
PLANARITY_TOLERANCE = 0.001


@dataclass(frozen=True)
class PenModel:
    """Marker ids, their corners in the pen frame (N, 4, 3; TL TR BR BL, m), the tip (3,) or None."""

    ids: tuple[int, ...]
    corners: np.ndarray
    marker_size: float
    dictionary: str
    tip: np.ndarray | None = None
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "corners", np.ascontiguousarray(self.corners, dtype=np.float64))

    def marker_corners(self, marker_id: int) -> np.ndarray:
        return self.corners[self.ids.index(int(marker_id))]

    def index(self) -> dict[int, int]:
        return {m: i for i, m in enumerate(self.ids)}

    def normals(self) -> np.ndarray:
        """(N, 3) outward marker normals (the side the printed face looks to)."""
        c = self.corners
        n = np.cross(c[:, 3] - c[:, 0], c[:, 1] - c[:, 0])  # TL->BL x TL->TR: out of the printed face
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def with_tip(self, tip: np.ndarray, **meta: Any) -> "PenModel":
        return replace(self, tip=np.asarray(tip, dtype=float).reshape(3), meta={**self.meta, **meta})

    def cv_board(self) -> Any:
        """The model as an ``cv2.aruco.Board`` (any 3D arrangement), for OpenCV's matchImagePoints."""
        import cv2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.Board([c.astype(np.float32) for c in self.corners], d, np.array(self.ids, dtype=np.int32))

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "dictionary": self.dictionary,
                "marker_size_m": self.marker_size,
                "markers": [{"id": int(i), "corners": c.tolist()} for i, c in zip(self.ids, self.corners)],
                "tip": None if self.tip is None else self.tip.tolist(), "source": self.source, "meta": self.meta}


def nominal_model(edge: float = 0.022, marker_size: float = 0.020, dictionary: str = "DICT_4X4_50",
                  ids: tuple[int, ...] = tuple(range(11)), pen_length: float | None = 0.12) -> PenModel:
    """The designed pen: markers centred on faces 0..len(ids)-1 of a regular dodecahedron, pen frame at its
    centre, the tip ``pen_length`` beyond the 12th face (None: tip unknown)."""
    from surgapp.sim.pen import dodecahedron_layout, pen_geometry
    layout = dodecahedron_layout(edge)
    g = pen_geometry(layout, tuple(ids), marker_size, dictionary, pen_length or 0.0)
    model = PenModel(g.ids, g.corners, marker_size, dictionary, g.tip if pen_length else None,
                     source=f"nominal dodecahedron, edge {edge * 1000:g} mm",
                     meta={"edge_m": edge, "pen_length_m": pen_length})
    validate(model, "nominal model")
    return model


def validate(model: PenModel, where: str) -> PenModel:
    """Refuse a model tracking cannot use: too few markers, ids outside the dictionary, non-square markers."""
    import cv2
    names = [n for n in dir(cv2.aruco) if n.startswith("DICT_")]
    if model.dictionary not in names:
        from surgapp.validation import nearest
        raise ConfigError(f"{where}: unknown ArUco dictionary {model.dictionary!r}{nearest(model.dictionary, names)}")
    n_dict = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, model.dictionary)).bytesList.shape[0]
    if len(model.ids) < MIN_MARKERS:
        raise ConfigError(f"{where}: a pen model needs at least {MIN_MARKERS} markers, got {len(model.ids)}; "
                          "calibrate the pen again from a video that shows more faces")
    if len(set(model.ids)) != len(model.ids):
        dup = sorted({i for i in model.ids if model.ids.count(i) > 1})
        raise ConfigError(f"{where}: marker ids {dup} appear more than once")
    bad = [i for i in model.ids if not 0 <= i < n_dict]
    if bad:
        raise ConfigError(f"{where}: marker ids {bad} are not in {model.dictionary} (ids 0..{n_dict - 1}); "
                          "is the dictionary right?")
    c = model.corners
    if c.shape != (len(model.ids), 4, 3) or not np.all(np.isfinite(c)):
        raise ConfigError(f"{where}: every marker needs 4 finite corners [x, y, z] (m)")
    if not (model.marker_size > 0 and math.isfinite(model.marker_size)):
        raise ConfigError(f"{where}: marker_size_m must be a positive number (m), got {model.marker_size!r}")
    sides = np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2)
    off = np.abs(sides / model.marker_size - 1).max(axis=1)
    if np.any(off > SIDE_TOLERANCE):
        k = int(np.argmax(off))
        raise ConfigError(f"{where}: marker {model.ids[k]}'s sides are {np.round(sides[k] * 1000, 2).tolist()} mm, "
                          f"not the {model.marker_size * 1000:g} mm of marker_size_m (are the corners in metres?)")
    centred = c - c.mean(axis=1, keepdims=True)
    planarity = np.abs(np.einsum("nkj,nj->nk", centred, model.normals())).max(axis=1)
    if np.any(planarity > PLANARITY_TOLERANCE):
        k = int(np.argmax(planarity))
        raise ConfigError(f"{where}: marker {model.ids[k]}'s corners are not in one plane "
                          f"({planarity[k] * 1000:.1f} mm off)")
    if model.tip is not None and (model.tip.shape != (3,) or not np.all(np.isfinite(model.tip))):
        raise ConfigError(f"{where}: tip must be [x, y, z] (m) or null")
    return model


def model_from_dict(d: Any, where: str) -> PenModel:
    """A validated PenModel from the JSON form; ConfigError naming ``where`` and the bad key."""
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ConfigError(f"{where}: not a pen model file (expected \"format\": \"{FORMAT}\")")
    if d.get("version") != VERSION:
        raise ConfigError(f"{where}: pen model version {d.get('version')!r} is not supported (expected {VERSION})")
    markers = d.get("markers")
    if not isinstance(markers, list):
        raise ConfigError(f"{where}.markers: expected a list of {{\"id\": ..., \"corners\": [[x, y, z] x 4]}}")
    ids, corners = [], []
    for k, m in enumerate(markers):
        if not isinstance(m, dict) or not isinstance(m.get("id"), int) or isinstance(m.get("id"), bool):
            raise ConfigError(f"{where}.markers[{k}]: expected {{\"id\": <int>, \"corners\": [[x, y, z] x 4]}}")
        try:
            c = np.asarray(m.get("corners"), dtype=float)
        except (TypeError, ValueError):
            c = np.zeros(0)
        if c.shape != (4, 3):
            raise ConfigError(f"{where}.markers[{k}].corners: expected 4 corners [x, y, z] (m), got {m.get('corners')!r}")
        ids.append(m["id"])
        corners.append(c)
    size = d.get("marker_size_m")
    if not isinstance(size, (int, float)) or isinstance(size, bool):
        raise ConfigError(f"{where}.marker_size_m: expected the printed marker side (m), got {size!r}")
    tip = d.get("tip")
    if tip is not None:
        try:
            tip = np.asarray(tip, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.tip: expected [x, y, z] (m) or null, got {d.get('tip')!r}") from None
    dictionary = d.get("dictionary")
    if not isinstance(dictionary, str):
        raise ConfigError(f"{where}.dictionary: expected a name like \"DICT_4X4_50\", got {dictionary!r}")
    meta = d.get("meta", {})
    model = PenModel(tuple(ids), np.array(corners).reshape(-1, 4, 3), float(size), dictionary, tip,
                     str(d.get("source", "")), meta if isinstance(meta, dict) else {})
    return validate(model, where)


def load_model(path: str | Path) -> PenModel:
    """Read a pen model file; ConfigError naming the file for a missing, malformed or unusable one."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: pen model file not found; run the dodecapen object calibration first "
                          "(params.object_calibration = true) or give params.model = \"nominal\"")
    try:
        d = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not valid JSON ({e})") from None
    return model_from_dict(d, str(path))


def save_model(path: str | Path, model: PenModel, *, overwrite: bool = False) -> Path:
    """Write ``model`` atomically (refusing to replace a file unless ``overwrite``; the old one kept as .bak)."""
    validate(model, str(path))
    return atomic_write_json(path, model.to_dict(), overwrite=overwrite)
