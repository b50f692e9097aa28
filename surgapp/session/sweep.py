"""The sweep runner: spread independent units of work over a process pool or Dask distributed.

A *unit* is a key (a short string naming it, e.g. ``"A/SIFT+EPnP/batch-003"``) and a *spec*, a
picklable plain value (a frozen dataclass of config values).  A unit function ``fn(spec, seed)``
must be a module-level function (so spawned processes and Dask workers can import it), must not
touch shared state, and gets ``seed``, a ``numpy.random.SeedSequence`` derived from
(session seed, unit key) alone.  So the results are identical whichever executor ran them, in
whatever order, on however many workers.

Executors: ``"serial"`` (in this process), ``"process"`` (a spawn-context process pool) and
``"dask"`` (a ``distributed`` LocalCluster bound to 127.0.0.1 by default, or an existing scheduler
given by ``scheduler="tcp://host:port"``).
"""

from __future__ import annotations

import hashlib
import time
import traceback
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from surgapp.errors import Cancelled, ConfigError, SurgappError
from surgapp.session.workers import process_pool

EXECUTORS = ("serial", "process", "dask")


class SweepError(SurgappError):
    """A unit of work failed; the message names the unit and carries the worker's error."""


@dataclass(frozen=True)
class Unit:
    """One independent piece of work: a unique key and a picklable spec."""

    key: str
    spec: Any


@dataclass(frozen=True)
class SweepConfig:
    """How to run a sweep: executor name, worker count, and an optional Dask scheduler address."""

    executor: str = "process"
    workers: int = 2
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise ConfigError(f"sweep executor {self.executor!r} is not one of {', '.join(EXECUTORS)}")
        if self.workers < 1:
            raise ConfigError(f"sweep workers must be >= 1, got {self.workers}")
        if self.scheduler is not None and self.executor != "dask":
            raise ConfigError("a sweep scheduler address only applies to executor = \"dask\"")


def unit_seed(session_seed: int, key: str) -> np.random.SeedSequence:
    """The unit's SeedSequence: entropy = session seed, spawn key = the key's SHA-256 (stable across processes)."""
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    words = tuple(int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4))
    return np.random.SeedSequence(entropy=int(session_seed), spawn_key=words)


def _call(fn: Callable, spec: Any, seed: np.random.SeedSequence, key: str) -> tuple[str, Any, str | None]:
    """Run one unit where it lands; capture its error as text so every executor reports it alike."""
    try:
        return key, fn(spec, seed), None
    except SurgappError as exc:  # a user-facing failure: keep its message as is
        return key, None, f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - reported with the unit key, never swallowed
        return key, None, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"


class SweepRunner:
    """Runs ``fn`` over units with the configured executor; results come back in unit order."""

    def __init__(self, config: SweepConfig | None = None, *,
                 progress: Callable[[str], None] | None = None,
                 cancel_check: Callable[[], bool] = lambda: False,
                 on_result: Callable[[str, Any], None] | None = None) -> None:
        """``on_result(key, value)`` is called in this process as each unit finishes (completion order), so a
        long sweep can record its results as they arrive instead of only at the end."""
        self.config = config or SweepConfig()
        self.progress = progress or (lambda key: None)
        self.on_result = on_result
        self.cancel_check = cancel_check
        self.wall_s = 0.0

    def run(self, fn: Callable[[Any, np.random.SeedSequence], Any], units: Sequence[Unit],
            session_seed: int) -> list[Any]:
        """``[fn(u.spec, unit_seed(session_seed, u.key)) for u in units]``, possibly in parallel."""
        keys = [u.key for u in units]
        if len(set(keys)) != len(keys):
            dup = next(k for k in keys if keys.count(k) > 1)
            raise ConfigError(f"sweep unit keys must be unique; {dup!r} appears more than once")
        t0 = time.perf_counter()
        jobs = [(u.key, u.spec, unit_seed(session_seed, u.key)) for u in units]
        runner = {"serial": self._serial, "process": self._process, "dask": self._dask}[self.config.executor]
        done = runner(fn, jobs)
        self.wall_s = time.perf_counter() - t0
        return [done[k] for k in keys]

    # -- executors -------------------------------------------------------------------------------
    def _finish(self, out: dict, item: tuple[str, Any, str | None]) -> None:
        key, value, error = item
        if error is not None:
            raise SweepError(f"sweep unit {key!r} failed: {error}")
        out[key] = value
        if self.on_result is not None:
            self.on_result(key, value)
        self.progress(key)

    def _check_cancel(self) -> None:
        if self.cancel_check():
            raise Cancelled("sweep cancelled by the user")

    def _serial(self, fn: Callable, jobs: list) -> dict:
        out: dict = {}
        for key, spec, seed in jobs:
            self._check_cancel()
            self._finish(out, _call(fn, spec, seed, key))
        return out

    def _process(self, fn: Callable, jobs: list) -> dict:
        out: dict = {}
        with process_pool(min(self.config.workers, max(1, len(jobs)))) as pool:
            pending = {pool.submit(_call, fn, spec, seed, key) for key, spec, seed in jobs}
            try:
                while pending:
                    self._check_cancel()
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        try:
                            item = fut.result()
                        except BrokenProcessPool as exc:
                            raise SweepError(f"a sweep worker process died ({exc}); if this runs from a script, "
                                             "guard its entry point with `if __name__ == \"__main__\":` (spawned "
                                             "workers re-import it), else check memory and the unit's native "
                                             "code") from None
                        self._finish(out, item)
            except BaseException:
                _stop_now(pool, pending)
                raise
        return out

    def _dask(self, fn: Callable, jobs: list) -> dict:
        from distributed import Client, LocalCluster, as_completed

        cluster = None
        if self.config.scheduler:
            client = Client(self.config.scheduler, timeout="20s")
        else:
            cluster = LocalCluster(n_workers=self.config.workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None, silence_logs=40)
            client = Client(cluster)
        out: dict = {}
        run_id = uuid.uuid4().hex[:12]  # fresh keys: a shared scheduler must not reuse old results
        try:
            futures = [client.submit(_call, fn, spec, seed, key, key=f"surgapp-{run_id}-{key}", pure=False)
                       for key, spec, seed in jobs]
            try:
                for fut in as_completed(futures):
                    self._check_cancel()
                    self._finish(out, fut.result())
            except BaseException:
                client.cancel(futures)
                raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        return out


def _stop_now(pool: ProcessPoolExecutor, pending: set) -> None:
    """Cancel a process pool's queued units and end the running ones, so Ctrl-C returns within a second
    instead of after every unit already handed to a worker (minutes for a batch of rendered frames)."""
    for fut in pending:
        fut.cancel()
    workers = list(getattr(pool, "_processes", {}).values())  # no public API to end running work
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in workers:
        if proc.is_alive():
            proc.terminate()
    for proc in workers:
        proc.join(timeout=5)


def run_units(fn: Callable, units: Sequence[Unit], session_seed: int, config: SweepConfig | None = None,
              **kw: Any) -> list[Any]:
    """One-call form of ``SweepRunner(config, **kw).run(fn, units, session_seed)``."""
    return SweepRunner(config, **kw).run(fn, units, session_seed)


def monte_carlo_unit(spec: dict, seed: np.random.SeedSequence) -> dict:
    """A small CPU-bound reference unit (used by the sweep tests and benchmarks): draws and sums."""
    rng = np.random.default_rng(seed)
    n = int(spec.get("n", 10_000))
    if spec.get("fail"):
        raise ValueError(f"unit asked to fail (spec {spec})")
    for _ in range(int(spec.get("busy_repeats", 0))):  # a long-running unit, for the cancellation test
        rng.standard_normal((n, 3))
    x = rng.standard_normal((n, 3))
    return {"mean": x.mean(axis=0).tolist(), "hits": int((np.linalg.norm(x, axis=1) < 1.0).sum()),
            "first": float(x[0, 0])}
