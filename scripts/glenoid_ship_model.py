"""Make the glenoid plugin's shipped quality model from a completed, seeded run.

    surgapp run glenoid-train                      # or any completed glenoid run that trained its SVM
    python scripts/glenoid_ship_model.py sessions/glenoid-train/<run id> [--overwrite]

Copies the run's trained SVM (``artifacts/svm_model.json``) to ``plugins/surgapp_glenoid/svm_model.json``
with its provenance: session, seed, git commit, overrides and the training data summary (results.json
"training").  The model file records its factor scaling (raw / standardized / relative f1 with the training
rows' target model sizes) and whether and where it clips the factors into the training range, so a run that
loads it applies it exactly as trained.  The plugin predicts with it when a run has too few poses of both classes to train its own.
Refuses a run that did not complete or loaded its model instead of training one; never overwrites the
shipped model without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from surgapp.errors import ConfigError, SurgappError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "plugins" / "surgapp_glenoid" / "svm_model.json"


def provenance_of(run_dir: Path) -> dict:
    """Where the run's model came from, read from its run.json and results.json."""
    run = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    results = json.loads((run_dir / "results.json").read_text(encoding="utf-8")).get("data") or {}
    if run.get("plugin") != "glenoid" or run.get("status") != "completed":
        raise ConfigError(f"{run_dir}: a {run.get('plugin')!r} run with status {run.get('status')!r}; "
                          f"ship a model from a completed glenoid run")
    training = results.get("training") or {}
    if training.get("loaded_from"):
        raise ConfigError(f"{run_dir}: that run loaded its model ({training['loaded_from']}) instead of training one")
    return {"session": run.get("name"), "session_file": repo_relative(run.get("session_file")), "run_id": run.get("run_id"),
            "seed": run.get("seed"), "git_commit": run.get("git_commit"), "overrides": run.get("overrides"),
            "training": training, "datasets": [d.get("name") for d in results.get("conditions", {}).get("datasets", [])],
            "ground_truth": {k: (results.get("ground_truth") or {}).get(k)
                             for k in ("median_rot_deg", "median_trans_mm", "p90_trans_mm")}}


def repo_relative(path: str | None) -> str | None:
    """A session file's path relative to the repository (the shipped file must not name this machine's
    folders); a file outside the repository keeps only its name."""
    if not path:
        return path
    p = Path(path)
    if not p.is_absolute():
        return p.as_posix()
    try:
        return p.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return p.name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, default=SHIPPED)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing model file")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "plugins"))
    from surgapp_glenoid.factors import FACTOR_NAMES
    from surgapp_glenoid.quality import QualityPredictor
    try:
        prov = provenance_of(args.run_dir)
        model = QualityPredictor.load(args.run_dir / "artifacts" / "svm_model.json", feature_names=FACTOR_NAMES)
        model.save(args.out, overwrite=args.overwrite, provenance=prov)
    except (SurgappError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} from {args.run_dir} (session {prov['session']}, seed {prov['seed']}, commit "
          f"{prov['git_commit']}, {prov['training'].get('n_train')} training poses, {model.variant} factors"
          f"{', clipped into the training range' if model.range_clip else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
