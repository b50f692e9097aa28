"""Result tables: one list of row dicts written as CSV (for programs) and markdown (for reports and people).

Columns are the union of the rows' keys in first-seen order unless named.  An undefined value (None, NaN)
is an empty CSV cell and an em dash in markdown; markdown rounds floats, CSV keeps full precision.
Files are written atomically and never silently overwritten (``surgapp.results.fileio``).
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

from surgapp.results.fileio import atomic_write_text

#: a column: its key, or (key, title) for a markdown header other than the key
Column = str | tuple[str, str]

UNDEFINED = "—"


def columns_of(rows: Iterable[dict]) -> list[str]:
    """Every key of ``rows``, in the order first seen."""
    seen: dict[str, None] = {}
    for row in rows:
        for key in row:
            seen.setdefault(str(key), None)
    return list(seen)


def csv_text(rows: Sequence[dict], columns: Sequence[Column] | None = None) -> str:
    """The rows as CSV text with a header line (empty text for no rows and no columns)."""
    keys = [_key(c) for c in columns] if columns is not None else columns_of(rows)
    if not keys:
        return ""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(keys)
    for row in rows:
        writer.writerow([_csv_cell(row.get(k)) for k in keys])
    return buf.getvalue()


def markdown_table(rows: Sequence[dict], columns: Sequence[Column] | None = None, nd: int = 2) -> str:
    """A GitHub-flavoured markdown table; floats with ``nd`` decimals, undefined values as an em dash."""
    cols = list(columns) if columns is not None else columns_of(rows)
    if not cols:
        return ""
    keys, titles = [_key(c) for c in cols], [_title(c) for c in cols]
    lines = ["| " + " | ".join(_md_escape(t) for t in titles) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_md_cell(row.get(k), nd) for k in keys) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_table(rows: Sequence[dict], path_stem: str | os.PathLike, *, columns: Sequence[Column] | None = None,
                nd: int = 2, overwrite: bool = False) -> tuple[Path, Path]:
    """Write ``<stem>.csv`` and ``<stem>.md``; returns both paths.  Refuses existing files unless ``overwrite``."""
    stem = Path(path_stem)
    if stem.suffix in (".csv", ".md"):
        stem = stem.with_suffix("")
    csv_path, md_path = stem.with_name(stem.name + ".csv"), stem.with_name(stem.name + ".md")
    atomic_write_text(csv_path, csv_text(rows, columns), overwrite=overwrite)
    atomic_write_text(md_path, markdown_table(rows, columns, nd), overwrite=overwrite)
    return csv_path, md_path


def _key(c: Column) -> str:
    return c[0] if isinstance(c, tuple) else c


def _title(c: Column) -> str:
    return c[1] if isinstance(c, tuple) else c


def _undefined(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _csv_cell(v: Any) -> Any:
    if _undefined(v):
        return ""
    if hasattr(v, "item") and not isinstance(v, (list, tuple, dict)):  # numpy scalars
        v = v.item()
    return v


def _md_cell(v: Any, nd: int) -> str:
    if hasattr(v, "item") and not isinstance(v, (list, tuple, dict)):
        v = v.item()
    if _undefined(v):
        return UNDEFINED
    if isinstance(v, float):
        return f"{v:.{nd}f}" if math.isfinite(v) else str(v)
    return _md_escape(str(v))


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")
