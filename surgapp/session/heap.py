"""glibc's malloc in a long live run: camera-frame-sized buffers must go back to the system when freed.

glibc raises its mmap threshold each time a large mmap-ed block is freed (up to 32 MiB); from then on
frame-sized buffers (image copies, JPEG bytes: 0.1-1 MiB, many per frame) come from the heap and fragment it.
A live markers-sim run with images logged grew ~3 MiB per 1,000 frames that way (bench/soak.py).  Held at 32 KiB
each such buffer (a 640x480 frame's JPEG bytes are ~60 KiB) is its own mapping, unmapped on free: at glibc's
initial 128 KiB the JPEG-sized ones still fragmented the heap (bench/soak.py, 2,500 frames, load 2-5: glibc's
free-but-held heap +0.43 MiB per 1,000 frames of +0.53; at 32 KiB -0.11 of +0.16, one run each).
"""

from __future__ import annotations

import ctypes
import sys

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter (malloc.h)
MMAP_THRESHOLD_BYTES = 32 * 1024


def hold_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``nbytes`` (which also stops its growth); False where that cannot be done
    (not Linux, a C library without mallopt)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # this process's C library
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, int(nbytes)))
