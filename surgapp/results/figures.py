"""Saving matplotlib figures the way surgapp saves every file: atomically, never silently overwritten."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

from surgapp.results.fileio import atomic_write_bytes


def savefig_atomic(fig: Any, path: str | os.PathLike, *, dpi: int = 110, overwrite: bool = False,
                   close: bool = True, **savefig_kw: Any) -> Path:
    """Render ``fig`` in memory in the format of ``path``'s suffix (png, svg, pdf) and write it atomically.

    The figure is closed afterwards (``close``) so long runs do not accumulate pyplot figures.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=fmt, dpi=dpi, **savefig_kw)
    finally:
        if close:
            import matplotlib.pyplot as plt
            plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)
