"""Equality of a rewritten numerical form with the form it replaced, up to the last bits' rounding.

The speed rewrites (``tests/needle_ar/test_cheaper_forms.py`` and its siblings) were checked to the bit on the build
the project is developed on; another CPU's BLAS kernels or OpenCV's / numpy's SIMD paths may fuse a multiply-add or
sum in another order and round the last bit differently, which is not a defect of the form.  So: the same bits pass
at once; otherwise the values must agree within a few units in the last place of the array's largest value."""

from __future__ import annotations

import numpy as np


def assert_rounding_equal(got: object, want: object, ulps: int = 4) -> None:
    """``got`` is ``want`` (same shape and dtype, NaNs in the same places) to within ``ulps`` units in the last place of
    ``want``'s largest finite magnitude; exact for integer and boolean arrays."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape and got.dtype == want.dtype, (got.shape, got.dtype, want.shape, want.dtype)
    if got.tobytes() == want.tobytes():
        return
    if not np.issubdtype(want.dtype, np.floating):
        np.testing.assert_array_equal(got, want)
        return
    finite = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), finite)
    np.testing.assert_array_equal(got[~finite], want[~finite])
    scale = float(np.max(np.abs(want[finite]), initial=0.0))
    np.testing.assert_allclose(got[finite], want[finite], rtol=0.0, atol=ulps * np.finfo(want.dtype).eps * scale)
