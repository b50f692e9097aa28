"""Atomic, never-silently-overwriting writes for everything surgapp saves (calibrations, results)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from surgapp.errors import SurgappError


class FileExistsRefused(SurgappError):
    """Writing would replace an existing file and ``overwrite`` was not given."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = False,
                       backup: bool = True) -> Path:
    """Write ``data`` to ``path`` via a temp file + rename.

    An existing file is refused unless ``overwrite``; then the old one is kept as ``<name>.bak``
    when ``backup``.  A crash mid-write leaves the old file intact.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsRefused(f"{path} already exists; pass overwrite=True (the old file is kept as "
                                f"{path.name}.bak) or choose another name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give the file ordinary permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists() and backup:
            os.replace(path, path.with_name(path.name + ".bak"))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str, **kw: Any) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), **kw)


def atomic_write_json(path: str | os.PathLike, obj: Any, **kw: Any) -> Path:
    """JSON with numpy values converted, indented for people to read."""
    return atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n", **kw)


def _json_default(o: Any) -> Any:
    import numpy as np
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} as JSON")
