"""Object calibration against the true (glued-off) pen, on synthetic views with 0.1 px corner noise."""

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_dodecapen.object_calibration import View, calibrate, corner_errors
from surgapp_dodecapen.pen_model import nominal_model

from .synthetic import DIST, K, random_pose, true_pen, view


@pytest.mark.parametrize("seed", [1, pytest.param(4, marks=pytest.mark.slow)])
def test_every_corner_within_0_1_mm_of_the_true_pen(seed):
    rng = np.random.default_rng(seed)
    pen = true_pen(seed)
    views = [View(*view(pen, random_pose(rng, 0.22), rng)) for _ in range(45)]
    cal = calibrate(views, K, DIST, 0.020, "DICT_4X4_50")
    truth = {m: pen.corners[k] for k, m in enumerate(pen.ids)}
    errors = corner_errors(cal.model, truth)
    nominal = corner_errors(nominal_model(), truth)
    assert sorted(errors) == list(range(11))
    assert max(errors.values()) < 1e-4, errors
    assert max(nominal.values()) > 3 * max(errors.values())  # the gluing errors were real and are gone
    assert cal.refinement_rms_px < 0.2 and cal.refinement_rms_px < cal.initial_rms_px


def test_markers_never_seen_together_with_the_reference_are_named():
    rng = np.random.default_rng(2)
    pen = true_pen(2)
    views = []
    for _ in range(40):
        ids, corners = view(pen, random_pose(rng, 0.22), rng)
        # two groups that never share a view: {0..4} and {5..10}
        for group in ({0, 1, 2, 3, 4}, {5, 6, 7, 8, 9, 10}):
            keep = [k for k, m in enumerate(ids) if m in group]
            if keep:
                views.append(View(tuple(ids[k] for k in keep), corners[keep]))
    with pytest.raises(ConfigError, match=r"never seen together.*record views that show one of"):
        calibrate(views, K, DIST, 0.020, "DICT_4X4_50", reference=0)
