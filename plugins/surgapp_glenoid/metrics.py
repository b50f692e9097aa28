"""The paper's evaluation (paper 001, V) computed from frame-record arrays (records.to_arrays).

Table I    median E_r / E_t over every returned pose (baseline) and over the poses the SVM predicts
           accurate (filtered), per configuration x dataset.
Table II   precision and recall of the SVM against the Weighted Random Guesser (WRG): WRG calls a
           pose accurate with probability p, independent of it; p is swept until WRG's recall equals
           ours ("matched recall"), and the precisions are compared.  WRG's precision is then ~ the
           prevalence of accurate poses, so the gain measures what the factors add.
Fig. 4     per-position predicted R beside R_gt (the fraction of attempted frames whose pose is truly
           accurate).
Table III  selected vs rejected approach paths: median errors and % of poses within tolerance.
Summary    the mean relative reductions / gains the paper quotes, as fractions.
Analysis   per-factor ROC AUC for the accurate label, error quantiles.

Frames of the predictor's training split are excluded from Tables I and II by default, so the
numbers are held out (``exclude_training=False`` uses every frame, as the paper's wording allows).
"""

from __future__ import annotations

import math
import zlib
from typing import Sequence

import numpy as np
from sklearn.metrics import roc_auc_score

from .accuracy import ACCURATE_ROT_DEG, ACCURATE_TRANS_MM, is_accurate, pose_errors
from .consensus import consensus_ratio
from .factors import FACTOR_NAMES

__all__ = ["ACCURATE_ROT_DEG", "ACCURATE_TRANS_MM", "cells", "error_quantiles", "factor_auc", "is_accurate",
           "path_summary", "pose_errors", "positions", "precision_recall", "select", "summary", "table1",
           "table2", "table3", "wrg_matched"]

Arrays = dict[str, np.ndarray]
FACTOR_COLUMNS = ("f1", "f2", "f3")


def select(arrays: Arrays, mask: np.ndarray) -> Arrays:
    """The rows of every column where ``mask`` is True."""
    mask = np.asarray(mask, dtype=bool)
    return {k: v[mask] for k, v in arrays.items()}


def cells(arrays: Arrays) -> list[tuple[str, str]]:
    """(configuration, dataset) pairs present, sorted."""
    return sorted({(str(c), str(d)) for c, d in zip(arrays["configuration"], arrays["dataset"])})


def _cell_mask(arrays: Arrays, configuration: str, dataset: str) -> np.ndarray:
    return (arrays["configuration"] == configuration) & (arrays["dataset"] == dataset)


def _evaluated(arrays: Arrays, exclude_training: bool) -> np.ndarray:
    """Frames with a returned pose (the population the tables describe)."""
    mask = arrays["reachable"] & arrays["ok"]
    if exclude_training:
        mask &= ~arrays["in_training"]
    return mask


def _median(x: np.ndarray) -> float:
    return _quantile(x, 50)


def _quantile(x: np.ndarray, q: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else math.nan


# ------------------------------------------------------------------------------------------ Table I

def table1(arrays: Arrays, *, exclude_training: bool = True) -> list[dict]:
    """Rows: configuration, dataset, median_{rot_deg,trans_mm}_{baseline,filtered}, n_baseline, n_filtered."""
    rows = []
    base_all = _evaluated(arrays, exclude_training)
    for conf, ds in cells(arrays):
        base = base_all & _cell_mask(arrays, conf, ds)
        filt = base & (arrays["predicted"] == 1)
        rows.append({"configuration": conf, "dataset": ds,
                     "median_rot_deg_baseline": _median(arrays["err_rot_deg"][base]),
                     "median_rot_deg_filtered": _median(arrays["err_rot_deg"][filt]),
                     "median_trans_mm_baseline": _median(arrays["err_trans_mm"][base]),
                     "median_trans_mm_filtered": _median(arrays["err_trans_mm"][filt]),
                     "n_baseline": int(base.sum()), "n_filtered": int(filt.sum())})
    return rows


# ----------------------------------------------------------------------------------------- Table II

def precision_recall(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[float, float]:
    """(precision, recall) of the positive (accurate) class; NaN where undefined (0/0)."""
    y_true, y_pred = np.asarray(y_true, bool), np.asarray(y_pred, bool)
    tp = float(np.sum(y_true & y_pred))
    n_pred, n_pos = float(y_pred.sum()), float(y_true.sum())
    return (tp / n_pred if n_pred else math.nan), (tp / n_pos if n_pos else math.nan)


def wrg_matched(y_true: np.ndarray, target_recall: float, *, seed: int = 0, repeats: int = 20,
                grid: int = 1001) -> dict:
    """Weighted Random Guesser whose recall is matched to ``target_recall`` by sweeping p.

    For every p on a grid of ``grid`` values in [0, 1] the guesser labels each pose accurate when a
    seeded uniform draw is < p; recall and precision are averaged over ``repeats`` draws, and the p
    whose mean recall is closest to the target is taken.  Returns p, recall_wrg, precision_wrg.
    """
    y = np.asarray(y_true, bool)
    n_pos = int(y.sum())
    if n_pos == 0 or len(y) == 0 or not math.isfinite(target_recall):
        return {"p": math.nan, "recall_wrg": math.nan, "precision_wrg": math.nan}
    ps = np.linspace(0.0, 1.0, grid)
    rng = np.random.default_rng(seed)
    recall = np.zeros(grid)
    precision = np.zeros(grid)
    counted = np.zeros(grid)
    for _ in range(repeats):
        u = rng.random(len(y))
        # number of draws below each p, overall and among the accurate poses
        n_called = np.searchsorted(np.sort(u), ps, side="left")
        n_hit = np.searchsorted(np.sort(u[y]), ps, side="left")
        recall += n_hit / n_pos
        has = n_called > 0
        precision[has] += n_hit[has] / n_called[has]
        counted += has
    recall /= repeats
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(counted > 0, precision / np.maximum(counted, 1), np.nan)
    best = int(np.argmin(np.abs(recall - target_recall)))
    return {"p": float(ps[best]), "recall_wrg": float(recall[best]), "precision_wrg": float(precision[best])}


def _cell_seed(seed: int, configuration: str, dataset: str) -> int:
    return (int(seed) * 1_000_003 + zlib.crc32(f"{configuration}|{dataset}".encode())) % (2 ** 32)


def table2(arrays: Arrays, *, exclude_training: bool = True, seed: int = 0, repeats: int = 100) -> list[dict]:
    """Rows: configuration, dataset, matched_recall (ours), precision_wrg, precision_ours, plus
    recall_wrg (as achieved by the sweep), p_wrg, positive_rate_ours, prevalence, gain_ceiling, n and
    ``undefined``.  The WRG's labels are independent of the pose, so its expected precision is the
    prevalence whatever its rate p; the sweep sets p so that its recall equals ours (the paper's
    "equalize the recall scores").  The paper also says the WRG predicts "at the same rate as our
    system": for a pose-independent guesser both cannot hold at once (its recall is p), so p and our
    accepted share are both reported.

    Counted: held-out returned poses (the SVM's training frames are left out; unreachable positions and
    frames without a pose have no label to predict).  A cell is ``undefined`` (NaN precisions, left out
    of the summary's mean and listed there) when it has no accurate pose (recall 0/0), our SVM accepts
    none of its poses (precision 0/0: the WRG matched to recall 0 accepts none either) or none of its
    accurate ones (recall 0: the WRG matched to it again accepts none)."""
    rows = []
    evaluated = _evaluated(arrays, exclude_training) & (arrays["predicted"] >= 0)
    for conf, ds in cells(arrays):
        m = evaluated & _cell_mask(arrays, conf, ds)
        y = arrays["accurate"][m]
        ours = arrays["predicted"][m] == 1
        precision_ours, recall_ours = precision_recall(y, ours)
        wrg = wrg_matched(y, recall_ours, seed=_cell_seed(seed, conf, ds), repeats=repeats)
        undefined = ("no held-out pose" if not len(y) else "no accurate pose (recall undefined)" if not y.any()
                     else "the SVM accepts no pose (precision undefined)" if not ours.any()
                     else f"the SVM accepts none of the {int(y.sum())} accurate pose(s): the WRG matched to recall 0 "
                          f"accepts none (precision undefined)" if not (y & ours).any() else "")
        if undefined:
            precision_ours = wrg["precision_wrg"] = math.nan
        rows.append({"configuration": conf, "dataset": ds, "matched_recall": recall_ours,
                     "precision_wrg": wrg["precision_wrg"], "precision_ours": precision_ours,
                     "recall_wrg": wrg["recall_wrg"], "p_wrg": wrg["p"],
                     "positive_rate_ours": float(ours.mean()) if len(y) else math.nan,
                     "prevalence": float(y.mean()) if len(y) else math.nan, "n": int(m.sum()),
                     # a perfect predictor's gain over the WRG (precision 1 vs ~ the prevalence): easy cells cap it
                     "gain_ceiling": 1.0 / float(y.mean()) - 1.0 if len(y) and y.any() else math.nan,
                     "undefined": undefined})
    return rows


# -------------------------------------------------------------------------------- Fig. 4 (positions)

POSITION_KEYS = ("dataset", "configuration", "layer", "row", "col")


def positions(arrays: Arrays) -> list[dict]:
    """Per sampling position: reachable, n_f, n_poses, n_a, R, R_gt, defined, mean_decision.

    R and R_gt share the denominator n_f (attempted = captured frames); both are NaN where no frame
    returned a pose (``defined`` False) and for unreachable positions."""
    groups: dict[tuple, list[int]] = {}
    keys = zip(*(arrays[k] for k in POSITION_KEYS))
    for i, key in enumerate(keys):
        groups.setdefault(tuple(v.item() if hasattr(v, "item") else v for v in key), []).append(i)
    out = []
    for key, idx in groups.items():
        idx = np.asarray(idx)
        attempted = arrays["reachable"][idx]
        labels = np.where(arrays["ok"][idx], arrays["predicted"][idx], -1)
        # a pose that was returned but not predicted is a bug upstream, not a silent 'no pose'
        if np.any(arrays["ok"][idx] & attempted & (labels < 0)):
            raise ValueError(f"position {dict(zip(POSITION_KEYS, key))}: returned poses without a prediction")
        res = consensus_ratio(labels, attempted, arrays["decision"][idx])
        n_true = int(np.sum(attempted & arrays["ok"][idx] & arrays["accurate"][idx]))
        out.append({**dict(zip(POSITION_KEYS, key)), "reachable": bool(attempted.any()), "n_f": res.n_f,
                    "n_poses": res.n_poses, "n_a": res.n_a, "R": res.R,
                    "R_gt": n_true / res.n_f if res.defined else math.nan, "defined": res.defined,
                    "mean_decision": res.mean_decision})
    return out


# ---------------------------------------------------------------------------------------- Table III

def path_summary(arrays: Arrays, mask: np.ndarray) -> dict:
    """Median errors and % of returned poses within tolerance over the frames in ``mask``."""
    m = np.asarray(mask, bool) & arrays["reachable"]
    poses = m & arrays["ok"]
    n_poses = int(poses.sum())
    rot, trans = arrays["err_rot_deg"][poses], arrays["err_trans_mm"][poses]
    return {"median_rot_deg": _median(rot), "median_trans_mm": _median(trans),
            "within_tolerance_pct": 100.0 * float(arrays["accurate"][poses].mean()) if n_poses else math.nan,
            "n_frames": int(m.sum()), "n_poses": n_poses,
            # the spread beside the medians: a median near the tolerance hides how far the tail reaches
            **{f"p{q}_rot_deg": _quantile(rot, q) for q in (25, 75, 90)},
            **{f"p{q}_trans_mm": _quantile(trans, q) for q in (25, 75, 90)}}


def table3(arrays: Arrays, selected: np.ndarray, rejected: np.ndarray) -> dict:
    """``selected`` / ``rejected`` summaries and their relative difference (paper's last row):
    error reductions (rej - sel) / rej and the tolerance gain (sel - rej) / rej, as fractions."""
    sel, rej = path_summary(arrays, selected), path_summary(arrays, rejected)
    return {"selected": sel, "rejected": rej,
            "relative_difference": {
                "rot": _reduction(rej["median_rot_deg"], sel["median_rot_deg"]),
                "trans": _reduction(rej["median_trans_mm"], sel["median_trans_mm"]),
                "within_tolerance": _gain(sel["within_tolerance_pct"], rej["within_tolerance_pct"])}}


# ------------------------------------------------------------------------------------------ summary

def _reduction(before: float, after: float) -> float:
    return (before - after) / before if math.isfinite(before) and math.isfinite(after) and before > 0 else math.nan


def _gain(new: float, old: float) -> float:
    return (new - old) / old if math.isfinite(new) and math.isfinite(old) and old > 0 else math.nan


def _mean(values: Sequence[float]) -> float:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    return float(v.mean()) if len(v) else math.nan


def summary(table1_rows: Sequence[dict], table2_rows: Sequence[dict], table3_result: dict | None = None) -> dict:
    """Mean relative reductions (Table I), mean relative precision gain (Table II) and the Table III
    relative differences, all as fractions (the paper: 0.268, 0.259, 0.326, 0.961, 0.967, 1.49)."""
    t1_rot = [_reduction(r["median_rot_deg_baseline"], r["median_rot_deg_filtered"]) for r in table1_rows]
    t1_trans = [_reduction(r["median_trans_mm_baseline"], r["median_trans_mm_filtered"]) for r in table1_rows]
    gains = [_gain(r["precision_ours"], r["precision_wrg"]) for r in table2_rows]
    out = {
        "table1_mean_rot_reduction": _mean(t1_rot),
        "table1_mean_trans_reduction": _mean(t1_trans),
        "table2_mean_precision_gain": _mean(gains),
        "table2_mean_gain_ceiling": _mean([r.get("gain_ceiling", math.nan) for r, g in zip(table2_rows, gains)
                                           if math.isfinite(g)]),
        "table2_cells_ours_better": _mean([float(r["precision_ours"] > r["precision_wrg"]) for r in table2_rows
                                           if math.isfinite(r["precision_ours"]) and math.isfinite(r["precision_wrg"])]),
        # how many cells each mean covers: a cell without a filtered value / defined precision is left out
        "table1_cells_counted": int(sum(math.isfinite(x) for x in t1_rot)),
        "table2_cells_counted": int(sum(math.isfinite(x) for x in gains)),
        "cells_total": len(table1_rows),
        "table2_cells_undefined": [f"{r.get('configuration')}/{r.get('dataset')}: {r.get('undefined') or 'undefined'}"
                                   for r, g in zip(table2_rows, gains) if not math.isfinite(g)],
    }
    if table3_result is not None:
        rd = table3_result["relative_difference"]
        out.update({"table3_rot_reduction": rd["rot"], "table3_trans_reduction": rd["trans"],
                    "table3_within_tolerance_gain": rd["within_tolerance"]})
    return out


# ----------------------------------------------------------------------------------------- analysis

def factor_auc(arrays: Arrays, mask: np.ndarray | None = None) -> dict[str, float]:
    """ROC AUC of each factor (and of the SVM decision) as a score for 'accurate', over returned poses.

    0.5 = no information; below 0.5 the factor is informative with the opposite sign (f3: larger
    reprojection error, less accurate).  NaN when only one class is present."""
    m = arrays["reachable"] & arrays["ok"]
    if mask is not None:
        m &= np.asarray(mask, bool)
    y = arrays["accurate"][m]
    out = {}
    for col, name in zip(FACTOR_COLUMNS + ("decision",), FACTOR_NAMES + ("svm_decision",)):
        x = arrays[col][m]
        ok = np.isfinite(x)
        out[name] = float(roc_auc_score(y[ok], x[ok])) if len(np.unique(y[ok])) == 2 else math.nan
    return out


def error_quantiles(arrays: Arrays, mask: np.ndarray | None = None,
                    q: Sequence[float] = (0.1, 0.25, 0.5, 0.75, 0.9)) -> dict:
    """Quantiles of E_r and E_t over returned poses (baseline) and SVM-accepted ones (filtered)."""
    m = arrays["reachable"] & arrays["ok"]
    if mask is not None:
        m &= np.asarray(mask, bool)
    out = {"q": list(q)}
    for label, sel in (("baseline", m), ("filtered", m & (arrays["predicted"] == 1))):
        for col in ("err_rot_deg", "err_trans_mm"):
            x = arrays[col][sel]
            x = x[np.isfinite(x)]
            out[f"{col}_{label}"] = np.quantile(x, q).tolist() if len(x) else [math.nan] * len(q)
    return out
