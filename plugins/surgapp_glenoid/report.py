"""Run artifacts: CSV and markdown tables, Fig. 4 heatmaps (predicted R beside R_gt per layer), path plots.

matplotlib with the Agg backend (no display needed).  Every file goes through surgapp.results.fileio (atomic,
never silently overwritten).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgapp.results import tables
from surgapp.results.figures import savefig_atomic
from surgapp.results.fileio import atomic_write_text

PAPER_TARGETS = {
    "table1_mean_rot_reduction": (0.25, 0.268), "table1_mean_trans_reduction": (0.25, 0.259),
    "table2_mean_precision_gain": (0.30, 0.326), "table3_rot_reduction": (0.90, 0.961),
    "table3_trans_reduction": (0.90, 0.967),
}


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return "—" if math.isnan(v) else f"{v:.{nd}f}"
    return str(v)


def rows_csv(path: Path, rows: Sequence[dict]) -> Path:
    return atomic_write_text(path, tables.csv_text(rows))


def markdown_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]], nd: int = 2) -> str:
    return tables.markdown_table(rows, columns, nd)


T1_COLS = [("configuration", "Configuration"), ("dataset", "Dataset"), ("median_rot_deg_baseline", "E_r base (deg)"),
           ("median_rot_deg_filtered", "E_r ours (deg)"), ("median_trans_mm_baseline", "E_t base (mm)"),
           ("median_trans_mm_filtered", "E_t ours (mm)"), ("n_baseline", "poses"), ("n_filtered", "kept")]
T2_COLS = [("configuration", "Configuration"), ("dataset", "Dataset"), ("matched_recall", "Matched recall"),
           ("precision_wrg", "Precision WRG"), ("precision_ours", "Precision ours"), ("prevalence", "Accurate share"),
           ("positive_rate_ours", "Accepted share (ours)"), ("p_wrg", "WRG p"), ("n", "held-out poses"),
           ("undefined", "undefined because")]


def _changed(d: dict) -> str:
    """The fields a session changed from the shipped dataset of that name (its description names the shipped ones)."""
    from .datasets import DATASETS
    shipped = DATASETS.get(d["name"])
    if shipped is None:
        return ""
    ref = shipped.to_json()
    diff = [f"{k}={d[k]!r}" for k in d if k != "description" and k in ref
            and (list(d[k]) if isinstance(d[k], (list, tuple)) else d[k])
            != (list(ref[k]) if isinstance(ref[k], (list, tuple)) else ref[k])]
    return f"; **changed by the session: {', '.join(diff)}**" if diff else ""


def _table3_md(t3: dict) -> str:
    out = []
    if t3.get("rule"):
        flagged = (", a trial flagged at the start at every distance" if t3.get("with_flagged")
                   else "; trials flagged at the start excluded")
        out.append(f"Rejected paths: `{t3['rule']}`, re-sampled at the selected path's distances{flagged}.\n\n")
    if t3.get("selected"):
        rows = [{"path": "selected", **t3["selected"]}, {"path": "rejected", **t3["rejected"]}]
        out.append(markdown_table(rows, [("path", "Path"), ("median_rot_deg", "E_r (deg)"),
                                         ("median_trans_mm", "E_t (mm)"), ("within_tolerance_pct", "within tol. (%)"),
                                         ("p75_rot_deg", "E_r p75"), ("p90_rot_deg", "E_r p90"),
                                         ("p75_trans_mm", "E_t p75"), ("p90_trans_mm", "E_t p90"),
                                         ("n_frames", "frames"), ("n_poses", "poses")]))
        out.append("\nEvery re-sampled frame and the population it counts in: `table3_poses.csv`; the error "
                   "distributions: `table3_errors.png`.\n")
        rd = t3["relative_difference"]
        out.append(f"\nRelative difference: rotation {_fmt(rd['rot'])}, translation {_fmt(rd['trans'])}, "
                   f"within tolerance {_fmt(rd['within_tolerance'])} (fractions); trials {t3.get('trials')}\n")
        for pt in t3.get("per_trial", []):
            se, rj = pt["selected"], pt["rejected"]
            out.append(f"- trial {pt['trial']}: selected {_fmt(se['median_rot_deg'])} deg / "
                       f"{_fmt(se['median_trans_mm'])} mm ({_fmt(se['within_tolerance_pct'], 1)}% in tol.) vs rejected "
                       f"{pt['rejected_directions']} {_fmt(rj['median_rot_deg'])} deg / {_fmt(rj['median_trans_mm'])} mm "
                       f"({_fmt(rj['within_tolerance_pct'], 1)}%, {rj['n_poses']}/{rj['n_frames']} frames with a pose)\n")
        if t3.get("diagnosis"):
            out.append(_diagnosis_md(t3["diagnosis"]))
    else:
        out.append(f"{t3.get('note', 'no navigation trials')}\n")
    for e in t3.get("excluded", []):
        out.append(f"- excluded trial {e['trial']}: {e['why']}\n")
    return "".join(out)


def _diagnosis_md(dg: dict) -> str:
    """Why the paths' poses are wrong, from the simulator's truth (correspondences.diagnose)."""
    rows = [{"path": role, **dg[role]} for role in ("selected", "rejected") if dg.get(role)]
    out = [f"\nWhy poses are wrong (simulation truth: a match is true within {_fmt(dg['true_match_px'], 1)} px of "
           f"its true projection; gross = E_r > {_fmt(dg['gross']['rot_deg'], 0)} deg or E_t > "
           f"{_fmt(dg['gross']['trans_mm'], 0)} mm; oracle = SQPnP on the true matches alone):\n\n"]
    out.append(markdown_table(rows, [("path", "Path"), ("poses", "poses"), ("median_inliers", "inliers (median)"),
                                     ("all_inliers_true_pct", "all inliers true (%)"),
                                     ("majority_wrong_inliers_pct", "false consensus (%)"),
                                     ("gross_pct", "gross (%)"), ("gross_all_inliers_true_pct", "gross, all true (%)"),
                                     ("gross_median_inliers", "gross: inliers"),
                                     ("oracle_median_rot_deg", "oracle E_r"), ("oracle_median_trans_mm", "oracle E_t")],
                              nd=1))
    for role in ("selected", "rejected"):
        if dg.get(role):
            parts = [f"{b['inliers']}: {b['poses']} poses {_fmt(b['median_rot_deg'])} deg / "
                     f"{_fmt(b['median_trans_mm'])} mm, {_fmt(b['within_tolerance_pct'], 0)}% in tol."
                     for b in dg[role]["by_inliers"]]
            out.append(f"- {role} by inlier count: " + "; ".join(parts) + "\n")
    return "".join(out)


def _training_md(results: dict) -> str:
    """Where the quality model came from (trained here, loaded, or the shipped fallback) and how often each
    cell returned a pose, with the keypoints found per frame (what a feature-poor target shows)."""
    tr = results.get("training") or {}
    out = ["\n## Quality model and poses\n\n"]
    if tr.get("fallback"):
        out.append(f"**{tr['fallback']}.**  \n")
    if tr.get("loaded_from"):
        prov = tr.get("model_provenance") or {}
        out.append(f"Model loaded from `{tr['loaded_from']}`" + (
            f" (trained in session {prov.get('session')}, seed {prov.get('seed')}, commit {prov.get('git_commit')}, "
            f"{(prov.get('training') or {}).get('n_train')} poses)" if prov else "") + "  \n")
    else:
        out.append(f"Model trained on {tr.get('n_train')} poses of {tr.get('dataset')}/{tr.get('configuration')} "
                   f"({_fmt(100 * tr['accurate_share'] if tr.get('accurate_share') is not None else None, 0)} % "
                   f"accurate)  \n")
    if tr.get("factors"):
        sizes = ", ".join(f"{k} {v}" for k, v in (tr.get("target_model_features") or {}).items())
        out.append(f"Factor scaling: {tr['factors']}" + (
            f" (f1 divided by the target model's feature count: {sizes})" if tr["factors"] == "relative" else "")
            + (", each factor clipped into the training rows' range" if tr.get("range_clip") else "") + "  \n")
    rates = (results.get("analysis") or {}).get("pose_rate") or {}
    feats = results.get("features") or {}
    rows = [{"cell": k, "pose_rate": v, **feats.get(k, {})} for k, v in rates.items()]
    if rows:
        out.append("\n" + markdown_table(rows, [("cell", "Configuration/dataset"), ("pose_rate", "frames with a pose"),
                                                ("median_keypoints", "keypoints per frame (median)"),
                                                ("median_matches", "matches per frame (median)")]))
    for r in rows:
        if not r["pose_rate"]:
            out.append(f"\n{r['cell']} returned no pose in any frame (median {_fmt(r.get('median_keypoints'), 0)} "
                       f"keypoints per frame): the target gives too few features for a pose under these conditions; "
                       f"its Table I/II cells are undefined.\n")
    return "".join(out)


def markdown_report(results: dict) -> str:
    """The run's report: conditions, Tables I-III, summary against the paper, analysis."""
    out = ["# Glenoid pose-quality prediction (paper 001) — simulated reproduction\n"]
    for w in results.get("ground_truth", {}).get("warnings", []):
        out.append(f"\n> **Warning:** {w}\n")
    out.append("\n## Conditions\n")
    out.append(f"Error sources: `{results['conditions']['error_sources']}`  \n")
    cam = results["conditions"]["camera"]
    out.append(f"Camera: {cam['size']}, calibration RMS {cam['calibration_rms_px']:.3f} px, focal error "
               f"{cam['focal_error_pct']:.2f}%, principal point error {cam['principal_point_error_px']:.2f} px  \n")
    gt = results["ground_truth"]
    out.append(f"Ground truth (ArUco grid vs simulator): median {_fmt(gt.get('median_rot_deg'))} deg / "
               f"{_fmt(gt.get('median_trans_mm'))} mm, p90 {_fmt(gt.get('p90_rot_deg'))} deg / "
               f"{_fmt(gt.get('p90_trans_mm'))} mm over {gt.get('positions')} positions")
    sv = gt.get("single_view_grid") or {}
    if sv.get("positions_seen"):
        out.append(f" (each view's own grid would have given median {_fmt(sv.get('median_rot_deg'))} deg / "
                   f"{_fmt(sv.get('median_trans_mm'))} mm, p90 {_fmt(sv.get('p90_rot_deg'))} / "
                   f"{_fmt(sv.get('p90_trans_mm'))})")
    if isinstance(gt.get("reused"), dict):
        ru = gt["reused"]
        out.append(f" of {', '.join(gt.get('datasets', []))} (sampled in this run); {_fmt(ru.get('median_rot_deg'))} deg / "
                   f"{_fmt(ru.get('median_trans_mm'))} mm over {ru.get('positions')} positions in the reused run")
    out.append("  \n")
    if results["conditions"].get("workspace_from"):
        out.append(f"Workspace sampling of {', '.join(results['conditions'].get('reused_datasets', []))} reused from "
                   f"`{results['conditions']['workspace_from']}`  \n")
    out.append("\n| Dataset | Target | Description |\n|---|---|---|\n")
    for d in results["conditions"]["datasets"]:
        out.append(f"| {d['name']} | {d['target']} ({d['enhance']}) | {d['description']}{_changed(d)} |\n")
    out.append(_training_md(results))
    factors = results.get("training", {}).get("factors", "raw")
    setting = {"raw": "raw factors: the paper's setting",
               "relative": "relative factors: f1 as the share of the target model's features, z-scored"}.get(
        factors, f"{factors} factors")
    out.append(f"\n## Table I — median error, baseline vs filtered (SVM on {setting})\n\n")
    out.append(markdown_table(results["table1"], T1_COLS))
    out.append("\n## Table II — precision at matched recall vs the Weighted Random Guesser\n\n")
    out.append(markdown_table(results["table2"], T2_COLS))
    t3 = results.get("table3") or {}
    out.append("\n## Table III — selected vs rejected approach paths\n\n")
    out.append(_table3_md(t3))
    if t3.get("variant_paired_trials") is not None:
        out.append("\n### Variant: only trials that have a selected path\n\n")
        out.append(_table3_md(t3["variant_paired_trials"]))
    if t3.get("variant_lower_ranked") is not None:
        out.append("\n### Variant: every starting direction ranked below the selected one counts as rejected\n\n")
        out.append(_table3_md(t3["variant_lower_ranked"]))
    if t3.get("directions"):
        out.append("\n### Re-sampled paths by direction (every distance)\n\n")
        rows = [{"trial": t["trial"], "dataset": t["dataset"], **p} for t in t3["directions"] for p in t["paths"]]
        out.append(markdown_table(rows, [("trial", "Trial"), ("dataset", "Dataset"), ("direction", "Direction"),
                                         ("selected", "selected"), ("R_start", "R at start"),
                                         ("R_gt_start", "R_gt at start (re-sampled)"),
                                         ("R_pred_start_resampled", "R at start (re-sampled)"),
                                         ("median_rot_deg", "E_r (deg)"), ("median_trans_mm", "E_t (mm)"),
                                         ("within_tolerance_pct", "within tol. (%)"), ("pose_rate", "pose rate")]))
    out.append("\n## Navigation trials\n\n| Trial | Dataset | Outcome | Path (direction@m: R) |\n|---|---|---|---|\n")
    for i, t in enumerate(results.get("navigation", [])):
        path = ", ".join(f"{p['direction']}@{p['distance_m']:.2f}: {_fmt(p['R'])}" for p in t["path"]) or "—"
        out.append(f"| {i} | {t['dataset']} | {t['outcome']} | {path} |\n")
    out.append("\n## Summary against the paper's targets\n\n| Quantity | Ours | Target | Paper |\n|---|---|---|---|\n")
    for k, v in results["summary"].items():
        if isinstance(v, list):
            out.append(f"| {k} | {'; '.join(map(str, v)) or '—'} | | |\n")
            continue
        tgt, paper = PAPER_TARGETS.get(k, (None, None))
        out.append(f"| {k} | {_fmt(v, 3)} | {'>= ' + _fmt(tgt) if tgt is not None else ''} | {_fmt(paper, 3)} |\n")
    other = next((k.removeprefix("ablation_") for k in results if k.startswith("ablation_")), "")
    abl = results.get(f"ablation_{other}", {}).get("summary")
    if abl:
        out.append(f"\n### Ablation: the SVM on {other} factors\n\n")
        out.append("".join(f"- {k}: {_fmt(v, 3)}\n" for k, v in abl.items()))
    an = results.get("analysis", {})
    if an:
        out.append("\n## Analysis: per-factor ROC AUC for 'accurate' (0.5 = no information)\n\n")
        for cell, auc in an.get("factor_auc", {}).items():
            out.append(f"- {cell}: " + ", ".join(f"{k} {_fmt(v, 3)}" for k, v in auc.items()) + "\n")
    return "".join(out)


def heatmaps(path: Path, position_rows: Sequence[dict], configuration: str, dataset: str, layers: Sequence[float],
             grid: int, angles: Sequence[float]) -> Path:
    """Fig. 4: per layer, predicted R beside R_gt; white = no pose at all, hatched grey = unreachable."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in position_rows if r["configuration"] == configuration and r["dataset"] == dataset
            and r["layer"] < len(layers)]
    fig, axes = plt.subplots(2, len(layers), figsize=(2.3 * len(layers) + 1, 5), squeeze=False)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="white")
    im = None
    for li, d in enumerate(layers):
        for k, (key, title) in enumerate((("R", "predicted R"), ("R_gt", "R_gt"))):
            M = np.full((grid, grid), np.nan)
            unreachable = np.zeros((grid, grid), bool)
            for r in rows:
                if r["layer"] == li:
                    if not r["reachable"]:
                        unreachable[r["row"], r["col"]] = True
                    elif r["defined"]:
                        M[r["row"], r["col"]] = r[key]
            ax = axes[k, li]
            im = ax.imshow(np.ma.masked_invalid(M), vmin=0, vmax=1, cmap=cmap, origin="lower",
                           extent=(angles[0] - 2.5, angles[-1] + 2.5, angles[0] - 2.5, angles[-1] + 2.5))
            for (i, j) in zip(*np.nonzero(unreachable)):
                ax.add_patch(plt.Rectangle((angles[j] - 2.5, angles[i] - 2.5), 5, 5, facecolor="0.6",
                                           hatch="//", edgecolor="0.3"))
            ax.set_title(f"{title}\n{d:.2f} m", fontsize=8)
            ax.set_xlabel("phi (deg)", fontsize=7)
            ax.set_ylabel("theta (deg)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"{configuration} — dataset {dataset}: white = no pose, hatched = unreachable", fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.6)
    return savefig_atomic(fig, path)


def navigation_plot(path: Path, trial: dict, directions: Sequence[tuple[float, float]], distances: Sequence[float],
                    threshold: float) -> Path:
    """R at every evaluated stop (direction x distance) with the path the robot took, one panel per trial."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    M = np.full((len(directions), len(distances)), np.nan)
    for s in trial["R_at_stops"]:
        M[s["direction"], s["stop"]] = np.nan if s["R"] is None else s["R"]
    cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="0.85")
    ax.imshow(M, vmin=0, vmax=1, cmap=cmap, aspect="auto")
    for s in trial["R_at_stops"]:
        txt = "—" if s["R"] is None else f"{s['R']:.2f}"
        ax.text(s["stop"], s["direction"] - 0.22, txt, ha="center", va="center", fontsize=7)  # above the path line
    if trial["path"]:
        ys = [p["direction"] for p in trial["path"]]
        ax.plot(range(len(ys)), ys, "k-o", lw=2, ms=4, label="path taken")
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xticks(range(len(distances)), [f"{d:.2f}" for d in distances], fontsize=7)
    ax.set_yticks(range(len(directions)), [f"{i}: ({t:g},{p:g})" for i, (t, p) in enumerate(directions)], fontsize=7)
    ax.set_xlabel("distance to target (m)")
    ax.set_ylabel("direction (theta, phi deg)")
    ax.set_title(f"dataset {trial['dataset']}: {trial['outcome']} (threshold R = {threshold})", fontsize=9)
    fig.tight_layout()
    return savefig_atomic(fig, path)


def table3_error_plot(path: Path, selected: dict[str, np.ndarray], rejected: dict[str, np.ndarray],
                      tolerance: tuple[float, float]) -> Path:
    """Empirical CDFs of the rotation and translation errors of the poses on the selected and on the rejected
    paths (Table III's two populations), the tolerance marked: where each median sits and how far the
    rejected paths' tail reaches, which the medians alone do not say."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.4))
    for ax, key, unit, tol in zip(axes, ("rot", "trans"), ("deg", "mm"), tolerance):
        for name, errs, colour in (("selected", selected[key], "tab:green"), ("rejected", rejected[key], "tab:red")):
            x = np.sort(np.asarray(errs, float)[np.isfinite(errs)])
            if len(x):
                ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", color=colour,
                        label=f"{name} (n = {len(x)}, median {np.median(x):.2f})")
        ax.axvline(tol, color="k", ls="--", lw=1, label=f"tolerance {tol:g} {unit}")
        ax.set_xscale("log")
        ax.set_xlabel(f"{'rotation' if key == 'rot' else 'translation'} error ({unit})")
        ax.set_ylabel("share of poses")
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Table III: pose errors along the selected and the rejected paths", fontsize=9)
    fig.tight_layout()
    return savefig_atomic(fig, path)
