"""Dropping views after a run: the user looks at the per-view errors, drops a view, and the calibration is repeated.

An intrinsics run keeps its views in ``artifacts/views.json`` (every taken view's board and image points, the
image size, the board and the calibration settings; readable JSON, never pickle).  ``recalibrate(views_file,
drop)`` calibrates again from the views not dropped, with the same outlier rejection, writes the result beside
the run's own calibration as ``artifacts/calibration-edited.json`` (+ ``.yaml``; a previous edit is kept as
``.bak``) and returns results.json-shaped data in which the dropped views are marked.  The GUI panel calls it;
it runs headless as well (tests, scripts).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_json
from surgapp.validation import json_loads
from surgapp.vision.calibrate import CalibrationOutcome, calibrate_views
from surgapp.vision.calibration import save_calibration

VIEWS_FILE = "views.json"
VIEWS_FORMAT = "surgapp-calibration-views"
EDITED_STEM = "calibration-edited"


@dataclass(frozen=True)
class SavedViews:
    """A run's views and what is needed to calibrate from them again."""

    path: Path
    size: tuple[int, int]
    board: dict
    device: str
    settings: dict  # model, reject_factor, min_views
    capture: dict  # frames, frames_with_board, coverage_pct
    views: tuple[Any, ...]  # capture.View


def write_views(artifacts: Path, views: Sequence[Any], size: tuple[int, int], board: dict, device: str,
                config: dict, capture: dict) -> Path:
    """artifacts/views.json: what ``recalibrate`` needs."""
    doc = {"format": VIEWS_FORMAT, "version": 1, "image_size": list(size), "board": board, "device": device,
           "settings": {k: config[k] for k in ("model", "reject_factor", "min_views")}, "capture": capture,
           "views": [{"frame": v.frame_index, "stamp": v.stamp, "ids": v.ids.tolist(),
                      "object_points": v.object_points.tolist(), "image_points": v.image_points.tolist()}
                     for v in views]}
    return atomic_write_json(Path(artifacts) / VIEWS_FILE, doc)


def load_views(path: str | Path) -> SavedViews:
    """Read a views.json; ConfigError naming the file when it is not one."""
    from surgapp_camera_calib.capture import View
    path = Path(path)
    try:
        doc = json_loads(path.read_text(encoding="utf-8"))
        if doc.get("format") != VIEWS_FORMAT:
            raise ValueError(f"not a calibration views file (format {doc.get('format')!r})")
        views = tuple(View(int(v["frame"]), float(v["stamp"]), np.asarray(v["object_points"], float).reshape(-1, 3),
                           np.asarray(v["image_points"], float).reshape(-1, 2), np.asarray(v["ids"], int))
                      for v in doc["views"])
        return SavedViews(path, tuple(doc["image_size"]), dict(doc["board"]), str(doc.get("device", "")),
                          dict(doc["settings"]), dict(doc["capture"]), views)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{path}: cannot read the calibration views ({exc})") from None


def recalibrate(views_file: str | Path, drop: Iterable[int]) -> dict:
    """Calibrate again without the views ``drop`` (indices into the run's views); see the module docstring."""
    from surgapp_camera_calib.intrinsics import results_data, to_calibration
    saved = load_views(views_file)
    dropped = sorted({int(k) for k in drop})
    bad = [k for k in dropped if not 0 <= k < len(saved.views)]
    if bad:
        raise ConfigError(f"drop: view {bad[0]} does not exist; the run has views 0 to {len(saved.views) - 1}")
    kept = [k for k in range(len(saved.views)) if k not in dropped]
    s = saved.settings
    if len(kept) < s["min_views"]:
        raise ConfigError(f"dropping {len(dropped)} of {len(saved.views)} views leaves {len(kept)}; at least "
                          f"{s['min_views']} are needed")
    sub = calibrate_views([saved.views[k].object_points for k in kept], [saved.views[k].image_points for k in kept],
                          saved.size, model=s["model"], reject_factor=s["reject_factor"], min_views=s["min_views"])
    outcome = _in_run_indices(sub, kept)
    calib = to_calibration(outcome, saved.board, device=saved.device)
    calib = dataclasses.replace(calib, meta={**calib.meta, "dropped_frames": [saved.views[k].frame_index
                                                                               for k in dropped]})
    artifacts = saved.path.parent
    files = [save_calibration(artifacts / f"{EDITED_STEM}{suffix}", calib, overwrite=True)
             for suffix in (".json", ".yaml")]
    data = results_data(outcome, list(saved.views), calib, saved.capture, dropped=dropped)
    data.update(files=[str(f) for f in files], views_file=str(saved.path))
    return data


def _in_run_indices(outcome: CalibrationOutcome, kept: list[int]) -> CalibrationOutcome:
    """The outcome of calibrating the kept views, with view indices into the run's full view list."""
    passes = tuple(dataclasses.replace(p, views=tuple(kept[i] for i in p.views)) for p in outcome.passes)
    return dataclasses.replace(outcome, passes=passes, rejected=tuple(kept[i] for i in outcome.rejected))
