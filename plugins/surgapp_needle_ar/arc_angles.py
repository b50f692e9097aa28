"""Angles along the needle's seen arc, shared by the centre line, the candidates' costs and the edge fit: the largest
cyclic gap of sorted angles (where the arc starts), the angles unwrapped from it, and points' eccentric anomalies on
an ellipse.  Written out for speed: numpy's general forms (``np.diff`` + ``np.append``, ``np.unwrap`` + ``np.roll``)
cost ~10-30 us a call of overhead here, several times a frame; these give the same values
(tests/needle_ar/test_edges.py, test_fast_forms.py).
"""

from __future__ import annotations

import math
import threading

import numpy as np

from surgapp.vision.circle_pose import Ellipse


def largest_gap(a: np.ndarray) -> int:
    """The index of the largest cyclic gap after each of the sorted angles ``a`` (rad): the first maximum of
    ``np.append(a[1:], a[0] + 2 pi) - a``, without building that array."""
    if len(a) < 2:
        return 0
    gaps = a[1:] - a[:-1]
    g = int(gaps.argmax())
    return len(a) - 1 if float(a[0]) + 2 * math.pi - float(a[-1]) > gaps[g] else g


def widest_inner_gap(a: np.ndarray) -> float:
    """The widest gap (rad) between consecutive sorted angles ``a`` other than their largest cyclic gap (where the
    seen arc starts and ends): where the seen arc is broken in two pieces; 0 with fewer than 3 angles."""
    if len(a) < 3:
        return 0.0
    gaps = np.empty(len(a))
    np.subtract(a[1:], a[:-1], out=gaps[:-1])
    gaps[-1] = float(a[0]) + 2 * math.pi - float(a[-1])
    gaps[int(gaps.argmax())] = 0.0
    return float(gaps.max())


def unwrapped_from(a: np.ndarray, g: int) -> np.ndarray:
    """``np.unwrap(np.roll(a, -(g + 1)))`` of sorted angles ``a`` (rad, in [-pi, pi]) whose largest gap follows
    index ``g``: every other gap is below pi, so the only jump is where the roll wrapped, corrected by unwrap's
    own arithmetic (the same values; np.unwrap's general machinery cost ~30 us a call)."""
    out = np.concatenate([a[g + 1:], a[:g + 1]])
    k = len(a) - g - 1  # the first angle after the wrap
    if 0 < k < len(a):
        dd = out[k] - out[k - 1]
        if abs(dd) >= math.pi:
            ddmod = np.mod(dd + math.pi, 2 * math.pi) - math.pi
            if ddmod == -math.pi and dd > 0:
                ddmod = math.pi
            out[k:] += ddmod - dd
    return out


def unwrapped_span(a: np.ndarray, g: int) -> float:
    """``max - min`` of ``unwrapped_from(a, g)`` (sorted angles ``a``, largest gap after ``g``) from its four candidate
    ends, without building the array: its two runs stay sorted (adding unwrap's one correction to a sorted run keeps
    its order), so its extremes are the runs' ends, each computed with the same operation as there (the same value;
    with fewer than 2 angles or a nan, the array's own max and min)."""
    n = len(a)
    if n < 2 or math.isnan(a[-1]):  # (a sort puts any nan last)
        out = unwrapped_from(a, g)
        return float(out.max() - out.min())
    k = n - g - 1  # the first angle after the wrap
    if 0 < k < n:
        dd = a[0] - a[n - 1]  # (``unwrapped_from``'s out[k] - out[k - 1])
        if abs(dd) >= math.pi:
            ddmod = np.mod(dd + math.pi, 2 * math.pi) - math.pi
            if ddmod == -math.pi and dd > 0:
                ddmod = math.pi
            c = ddmod - dd
            return float(max(a[n - 1], a[g] + c) - min(a[g + 1], a[0] + c))
    return float(a[n - 1] - a[0])


def eccentric_anomalies(e: Ellipse, pts: np.ndarray, *, cols: tuple[np.ndarray, np.ndarray] | None = None
                        ) -> np.ndarray:
    """The eccentric anomalies (rad) of points (N, 2) on ``e`` (``ellipse.ellipse_angles``' angles alone);
    ``cols``: the points' x and y columns when the caller has them as contiguous arrays (the same values)."""
    t = math.radians(e.theta_deg)
    c, s = math.cos(t), math.sin(t)
    x, y = (pts[:, 0], pts[:, 1]) if cols is None else cols
    dx, dy = x - e.cx, y - e.cy
    return np.arctan2((c * dy - s * dx) / e.b, (c * dx + s * dy) / e.a)


_SORTED = threading.local()  # per thread: ``sorted_anomalies``' last answer and what it was computed from


def sorted_anomalies(e: Ellipse, pts: np.ndarray) -> np.ndarray:
    """``np.sort(eccentric_anomalies(e, pts))``, read-only, the last answer remembered by value (the ellipse's five
    floats and the points as bytes, dtype and shape: never stale, no identity trusted): a frame's arc ends and its
    grasp ask it of one fit's ellipse and centre line."""
    key = (np.array([e.cx, e.cy, e.a, e.b, e.theta_deg]).tobytes(), pts.dtype.str, pts.shape, pts.tobytes())
    last = getattr(_SORTED, "last", None)
    if last is not None and last[0] == key:
        return last[1]
    psi = eccentric_anomalies(e, pts)
    psi.sort()
    psi.flags.writeable = False
    _SORTED.last = (key, psi)
    return psi
