"""Reuse a finished run's workspace sampling: the hours of rendering, without redoing them.

The full protocol's sampling (5 datasets x 294 positions x 20 frames) takes hours on two cores, while
training, the tables and the navigation trials take minutes.  ``params.workspace_from`` points at the run
directory of an earlier completed run; its ``artifacts/frames.csv`` replaces the sampling, after checking
that it was sampled under exactly the conditions this run describes (error sources, camera and its simulated
calibration, grid, scene; this run's configurations among its) -- otherwise the tables would silently mix
conditions.  Datasets are compared one by one: those defined exactly as in the earlier run are reused, the
others (changed or new) are sampled afresh, which gives the same frames as sampling everything (units are
seeded by their key).  Predictions in the file are dropped: this run trains and predicts afresh.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from surgapp.errors import ConfigError

from .records import NAN, FrameRecord, read_csv

#: What must be equal between the earlier run and this one (keys of results.json "conditions"); datasets are
#: compared one by one (see the module docstring).
COMPARED = ("error_sources", "camera", "grid")


@dataclass(frozen=True)
class RecordedSampling:
    """An earlier run's frame records (predictions cleared) and what it said about its sampling."""

    source: str
    run_id: str
    datasets: tuple[str, ...]            # the datasets reused (defined as in this run); records hold only these
    records: tuple[FrameRecord, ...]
    conditions: dict
    ground_truth: dict
    timings: dict

    def only(self, datasets: list[str]) -> "RecordedSampling":
        """The same sampling restricted to ``datasets`` (a subset of :attr:`datasets`)."""
        return replace(self, datasets=tuple(d for d in self.datasets if d in datasets),
                       records=tuple(r for r in self.records if r.dataset in datasets))


def load_recorded_sampling(run_dir: str | Path, expected: dict[str, Any], sim: dict,
                           configurations: list[str]) -> RecordedSampling:
    """The sampling of the completed run in ``run_dir``, checked against this run's ``expected`` conditions
    (JSON-clean, as results.json writes them), its ``[sim]`` table and its configurations."""
    run_dir = Path(run_dir)
    run_json, results_json, frames = run_dir / "run.json", run_dir / "results.json", run_dir / "artifacts" / "frames.csv"
    for path in (run_json, results_json, frames):
        if not path.is_file():
            raise ConfigError(f"params.workspace_from: {path} does not exist; give the directory of a completed "
                              f"glenoid run (e.g. sessions/glenoid-paper/<run id>)")
    run, results = _read_json(run_json), _read_json(results_json)
    if run.get("plugin") != "glenoid" or run.get("status") != "completed":
        raise ConfigError(f"params.workspace_from: {run_dir} is a {run.get('plugin')!r} run with status "
                          f"{run.get('status')!r}; only a completed glenoid run's sampling can be reused")
    data = results.get("data", results)
    cond = data.get("conditions") or {}
    source_grid = {k: v for k, v in (cond.get("grid") or {}).items() if k != "positions"}
    differ = [k for k in COMPARED if (source_grid if k == "grid" else cond.get(k)) != expected.get(k)]
    if (run.get("config") or {}).get("sim") != sim:
        differ.append("sim (the session's [sim] table)")
    source_ds = {d.get("name"): d for d in cond.get("datasets") or []}
    same = tuple(d["name"] for d in expected["datasets"] if source_ds.get(d["name"]) == d)
    if not same:
        differ.append("datasets")
    if differ:
        raise ConfigError(f"params.workspace_from: {run_dir} was sampled under other conditions ({', '.join(differ)} "
                          f"differ from this run's); reuse it only with the same session settings and seed, or "
                          f"leave workspace_from empty to sample afresh")
    records = read_csv(frames)
    found = {r.configuration for r in records}
    if not set(configurations) <= found:
        raise ConfigError(f"params.workspace_from: {frames} holds configurations {sorted(found)}, this run asks for "
                          f"{sorted(configurations)}; set params.configurations to these or a subset of them")
    cleared = tuple(replace(r, predicted=-1, decision=NAN, in_training=False) for r in records
                    if r.dataset in same and r.configuration in configurations)
    missing = [d for d in same if not any(r.dataset == d for r in cleared)]
    if missing:
        raise ConfigError(f"params.workspace_from: {frames} holds no frames of dataset(s) {missing} although "
                          f"{results_json} lists them; the run's artifacts are incomplete, sample afresh")
    return RecordedSampling(str(run_dir), str(run.get("run_id", "")), same, cleared, cond,
                            data.get("ground_truth") or {}, data.get("timings") or {})


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"params.workspace_from: cannot read {path} ({exc})") from None
