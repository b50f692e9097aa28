"""Atomic, never-silently-overwriting writes for everything surgapp saves (calibrations, results)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

from surgapp.errors import SurgappError


class FileExistsRefused(SurgappError):
    """Writing would replace an existing file and ``overwrite`` was not given."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = False,
                       backup: bool = True) -> Path:
    """Write ``data`` to ``path`` via a temp file + rename.

    An existing file is refused unless ``overwrite``; then the old one is kept as ``<name>.bak``
    when ``backup``.  A crash mid-write leaves the old file intact, and readers never see the path
    missing or half written.  Without ``overwrite`` the final step is a hard link, which fails if
    another writer created the file in the meantime, so nothing is ever replaced by a race.
    """
    path = Path(path)
    if path.is_dir():
        raise FileExistsRefused(f"{path} is a folder; give a file name inside it")
    if path.exists() and not overwrite:
        raise FileExistsRefused(_exists_message(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give the file ordinary permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            if path.exists() and backup:
                _backup(path)
            os.replace(tmp, path)
        else:
            _publish_new(Path(tmp), path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        from surgapp.session.diskspace import DiskFullError, disk_full_message, is_disk_full
        if is_disk_full(exc):
            raise DiskFullError(disk_full_message(path, len(data))) from None
        raise
    return path


def _exists_message(path: Path) -> str:
    return (f"{path} already exists; pass overwrite=True (the old file is kept as {path.name}.bak) "
            f"or choose another name")


def _backup(path: Path) -> None:
    """Keep the current ``path`` as ``<name>.bak`` while ``path`` itself stays in place (a hard link)."""
    bak = path.with_name(path.name + ".bak")
    bak.unlink(missing_ok=True)
    try:
        os.link(path, bak)
    except OSError:  # no hard links on this file system: copy it
        import shutil
        shutil.copy2(path, bak)


def _publish_new(tmp: Path, path: Path) -> None:
    """Move ``tmp`` to ``path`` only if ``path`` still does not exist."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsRefused(_exists_message(path)) from None
    except OSError:  # no hard links on this file system: best effort
        if path.exists():
            raise FileExistsRefused(_exists_message(path)) from None
        os.replace(tmp, path)
        return
    tmp.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str, **kw: Any) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), **kw)


def atomic_write_json(path: str | os.PathLike, obj: Any, **kw: Any) -> Path:
    """Strict JSON (any reader parses it) with numpy values converted, indented for people to read;
    NaN and infinities, which JSON cannot hold, are written as null (undefined)."""
    return atomic_write_text(path, strict_json_dumps(obj) + "\n", **kw)


def strict_json_dumps(obj: Any, *, indent: int | None = 2) -> str:
    """``json.dumps`` that never writes the non-standard ``NaN``/``Infinity`` tokens: they become null."""
    plain = json.loads(json.dumps(obj, default=json_default))
    return json.dumps(_finite_or_null(plain), indent=indent, allow_nan=False)


def _finite_or_null(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_or_null(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite_or_null(v) for v in o]
    return o


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what surgapp writes: numpy arrays and scalars, paths, read-only mappings."""
    import numpy as np
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, Mapping):
        return dict(o)
    raise TypeError(f"cannot write {type(o).__name__} as JSON")
