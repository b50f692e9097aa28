"""One row per captured (or unreachable) frame of a workspace-sampling run, and its CSV file.

The record is the hand-off between the experiment (which renders, estimates and scores frames) and
the metrics (which build the paper's tables).  Missing numbers are NaN, never None, so a column
converts straight to a float array.

Column meaning:
  dataset, configuration   e.g. "A", "SIFT-EPnP"
  layer, row, col, frame   sampling-grid position (layer 0 = nearest) and frame index at it
  reachable                the robot reached the position and the frame was captured; pose estimation
                           was *attempted* on exactly the reachable frames (the paper's n_f)
  ok                       the pipeline returned a pose that passed the sanity checks
  f1, f2, f3               quality factors (NaN when not ok), see factors.FACTOR_NAMES
  err_rot_deg, err_trans_mm   error against ground truth in the camera frame (NaN when not ok)
  accurate                 ok and err_trans_mm < 4 and err_rot_deg < 10 (False when not ok)
  predicted                SVM label 1 accurate / 0 inaccurate; -1 when not ok or not predicted
  decision                 SVM decision function value (NaN when not predicted)
  in_training              the frame belongs to the predictor's training split (metrics can exclude it)
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_text

NAN = math.nan


@dataclass(frozen=True)
class FrameRecord:
    dataset: str
    configuration: str
    layer: int
    row: int
    col: int
    frame: int
    reachable: bool
    ok: bool
    f1: float
    f2: float
    f3: float
    err_rot_deg: float
    err_trans_mm: float
    accurate: bool
    predicted: int = -1
    decision: float = NAN
    in_training: bool = False

    def __post_init__(self) -> None:
        # numpy scalars (np.float64, np.bool_) become plain Python values, so files and JSON stay clean
        for name, kind in _COERCE:
            value = getattr(self, name)
            if type(value) is not kind:
                object.__setattr__(self, name, kind(value))


COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(FrameRecord))
_TYPES = {f.name: f.type for f in fields(FrameRecord)}
_COERCE = tuple((name, {"str": str, "int": int, "bool": bool, "float": float}[t]) for name, t in _TYPES.items())
_DTYPES = {"str": object, "int": np.int64, "bool": bool, "float": np.float64}


def write_csv(path: str | os.PathLike, records: Iterable[FrameRecord], *, overwrite: bool = False) -> Path:
    """Write records as CSV (header = ``COLUMNS``) atomically; an existing file is refused unless ``overwrite``."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for rec in records:
        writer.writerow([_format(getattr(rec, name)) for name in COLUMNS])
    return atomic_write_text(path, buf.getvalue(), overwrite=overwrite)


def read_csv(path: str | os.PathLike) -> list[FrameRecord]:
    """Read a file written by :func:`write_csv`; a wrong header or a bad value names the line and column."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"frame-record file {path} does not exist; run the workspace sampling first")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise ConfigError(f"{path} is not a frame-record CSV: header {header!r}, expected {list(COLUMNS)}")
        out = []
        for lineno, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise ConfigError(f"{path}:{lineno}: {len(row)} values, expected {len(header)}")
            values = {}
            for name, text in zip(header, row):
                try:
                    values[name] = _parse(_TYPES[name], text)
                except ValueError as exc:
                    raise ConfigError(f"{path}:{lineno}: column {name!r}: {exc}") from None
            out.append(FrameRecord(**values))
    return out


def to_arrays(records: Sequence[FrameRecord]) -> dict[str, np.ndarray]:
    """Column arrays: str columns as object arrays, ints int64, bools bool, floats float64 (NaN = missing)."""
    cols: dict[str, list] = {name: [] for name in COLUMNS}
    for rec in records:
        for name in COLUMNS:
            cols[name].append(getattr(rec, name))
    return {name: np.asarray(vals, dtype=_DTYPES[_TYPES[name]]) for name, vals in cols.items()}


def _format(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def _parse(type_name: str, text: str) -> object:
    if type_name == "str":
        return text
    if type_name == "bool":
        if text not in ("0", "1", "True", "False"):
            raise ValueError(f"{text!r} is not a boolean (0/1)")
        return text in ("1", "True")
    if type_name == "int":
        return int(text)
    if type_name == "float":
        return float(text)
    raise ValueError(f"unknown column type {type_name}")
