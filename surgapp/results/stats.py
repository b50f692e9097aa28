"""Summary statistics of a sample for results and reports, with undefined values kept out."""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import numpy as np


def finite(values: Any) -> np.ndarray:
    """The finite values of ``values`` as a flat float array (NaN marks an undefined sample and is dropped)."""
    arr = np.asarray(values, dtype=float).ravel()
    return arr[np.isfinite(arr)]


def describe(values: Any) -> dict[str, float | int]:
    """n, mean, std (sample, ddof = 1), median, p90, min, max of the finite values.

    With no finite value every statistic but n is NaN (written as null in JSON); std needs two values.
    """
    x = finite(values)
    n = int(x.size)
    if n == 0:
        return {"n": 0, **{k: math.nan for k in ("mean", "std", "median", "p90", "min", "max")}}
    return {"n": n, "mean": float(x.mean()), "std": float(x.std(ddof=1)) if n > 1 else math.nan,
            "median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
            "min": float(x.min()), "max": float(x.max())}


def quantiles(values: Any, qs: Sequence[float] | Iterable[float] = (0.25, 0.5, 0.75, 0.9)) -> list[float]:
    """The ``qs`` quantiles (0..1, linear interpolation) of the finite values; NaN for each when there are none."""
    qs = [float(q) for q in qs]
    if any(not 0.0 <= q <= 1.0 for q in qs):
        raise ValueError(f"quantiles: every q must lie in [0, 1], got {qs}")
    x = finite(values)
    if x.size == 0:
        return [math.nan] * len(qs)
    return [float(v) for v in np.quantile(x, qs)]
