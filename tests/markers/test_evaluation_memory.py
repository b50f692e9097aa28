"""The markers evaluation's per-run statistics stay small however long a live run goes (issue 20 §4)."""

import sys

import numpy as np

from surgapp_markers.evaluation import RunningMean, Track, describe


def test_running_mean_equals_numpy_over_every_value_and_holds_two_numbers():
    rng = np.random.default_rng(5)
    chunks = [rng.normal(0.3, 0.1, size=int(k)) for k in rng.integers(1, 12, size=2000)]
    m = RunningMean()
    for c in chunks:
        m.add(c)
    assert m.n == sum(len(c) for c in chunks)
    assert np.isclose(m.mean, np.mean(np.concatenate(chunks)), rtol=1e-12)
    assert vars(m).keys() == {"n", "total"}
    assert RunningMean().mean is None


def test_a_track_keeps_pose_errors_as_8_byte_floats_with_exact_statistics():
    rng = np.random.default_rng(6)
    values = rng.gamma(2.0, 0.5, size=30_000)  # ~17 min at 30 Hz
    t = Track()
    for v in values:
        t.translation_mm.append(float(v))
    assert sys.getsizeof(t.translation_mm) < 9 * len(values) + 1024  # a Python float list would be ~32 B each
    assert describe(t.translation_mm) == describe(list(values))
