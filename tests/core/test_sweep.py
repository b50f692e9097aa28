"""The sweep runner gives identical results whichever executor ran the units (serial, process pool, Dask)."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.session.sweep import SweepConfig, SweepError, SweepRunner, Unit, monte_carlo_unit, unit_seed

UNITS = [Unit(f"cell-{i:02d}", {"n": 2000 + 10 * i}) for i in range(6)]


def _expected(seed: int) -> list[dict]:
    # Independent oracle: the documented seeding, computed by hand here.
    return [monte_carlo_unit(u.spec, unit_seed(seed, u.key)) for u in UNITS]


def test_unit_seed_depends_on_seed_and_key_only():
    a = np.random.default_rng(unit_seed(7, "A/x")).random(4)
    assert np.array_equal(a, np.random.default_rng(unit_seed(7, "A/x")).random(4))
    assert not np.array_equal(a, np.random.default_rng(unit_seed(8, "A/x")).random(4))
    assert not np.array_equal(a, np.random.default_rng(unit_seed(7, "A/y")).random(4))


def test_serial_matches_oracle_and_reports_progress():
    seen: list[str] = []
    out = SweepRunner(SweepConfig("serial"), progress=seen.append).run(monte_carlo_unit, UNITS, 11)
    assert out == _expected(11)
    assert sorted(seen) == [u.key for u in UNITS]


def test_process_pool_matches_serial():
    out = SweepRunner(SweepConfig("process", workers=2)).run(monte_carlo_unit, UNITS, 11)
    assert out == _expected(11)


def test_results_are_handed_over_as_each_unit_finishes():
    seen: list[tuple[str, dict]] = []
    progressed: list[str] = []

    def on_result(key, value):
        assert key not in progressed          # delivered before the unit counts as progress
        seen.append((key, value))
    out = SweepRunner(SweepConfig("process", workers=2), progress=progressed.append,
                      on_result=on_result).run(monte_carlo_unit, UNITS, 11)
    assert sorted(seen, key=lambda kv: kv[0]) == list(zip([u.key for u in UNITS], _expected(11)))
    assert out == _expected(11)


def test_dask_two_worker_loopback_cluster_matches_serial():
    out = SweepRunner(SweepConfig("dask", workers=2)).run(monte_carlo_unit, UNITS, 11)
    assert out == _expected(11)


def test_dask_existing_scheduler_address():
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None,
                      silence_logs=40) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        out = SweepRunner(SweepConfig("dask", scheduler=cluster.scheduler_address)).run(monte_carlo_unit, UNITS, 3)
    assert out == _expected(3)


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_failing_unit_names_the_unit(executor):
    units = UNITS[:2] + [Unit("bad-one", {"fail": True})]
    with pytest.raises(SweepError, match="bad-one.*asked to fail"):
        SweepRunner(SweepConfig(executor, workers=2)).run(monte_carlo_unit, units, 1)


def test_bad_config_and_duplicate_keys():
    with pytest.raises(ConfigError, match="not one of"):
        SweepConfig("threads")
    with pytest.raises(ConfigError, match="only applies"):
        SweepConfig("process", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ConfigError, match="unique"):
        SweepRunner(SweepConfig("serial")).run(monte_carlo_unit, [UNITS[0], UNITS[0]], 1)


def test_cancel_ends_running_units_at_once():
    import time

    from surgapp.errors import Cancelled
    long_units = [Unit(f"long-{i}", {"n": 200_000, "busy_repeats": 3000}) for i in range(4)]  # ~30 s each
    t0 = time.monotonic()
    calls = []

    def cancel() -> bool:
        calls.append(time.monotonic())
        return time.monotonic() - t0 > 1.5
    with pytest.raises(Cancelled):
        SweepRunner(SweepConfig("process", workers=2), cancel_check=cancel).run(monte_carlo_unit, long_units, 3)
    assert time.monotonic() - t0 < 12.0   # not after the ~30 s the running units would take
