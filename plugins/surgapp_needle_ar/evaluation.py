"""Grading against the simulator's truth: per-frame errors of each method, the tracking shares per sequence
(the paper's tracked / discarded / initialisation / not visible) and the accuracy summary.

Truth per frame is the sim's ``NeedleTruth`` (pose in the camera frame and the visible share of the wire's
centre line).  A normal's error is the angle between plane normals as lines; a normal more than 20 degrees
off is *wrong* (the ambiguity picked the other solution or the fit failed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from surgapp.results.stats import describe
from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA, offset
from surgapp_needle_ar.validation import DISCARDED, INIT, LOST, TRACKED

WRONG_NORMAL_DEG = 20.0
VISIBLE_SHARE = 0.3  # a frame counts as "needle visible" with at least this share of the arc seen


@dataclass
class Evaluation:
    """Collects one row per frame and method."""

    rows: list[dict] = field(default_factory=list)

    def add(self, *, sequence: str, frame: int, stamp: float, method: str, result, truth=None) -> dict:
        row = {"sequence": sequence, "frame": frame, "stamp": stamp, "method": method, "state": result.state,
               "ms": result.ms, "center_mm": math.nan, "normal_deg": math.nan, "visible": math.nan,
               "reason": result.choice.reason if result.choice is not None else "", "has_pose": result.pose is not None,
               "note": getattr(result, "note", ""), "predicted": bool(getattr(result, "predicted", False)),
               "edge_on": bool(getattr(result, "edge_on", False)), "source": getattr(result, "source", ""),
               "d2": math.nan}
        if truth is not None:
            row["visible"] = truth.visible_fraction
            if result.pose is not None:
                row["center_mm"] = 1e3 * float(np.linalg.norm(result.pose.center - truth.T_cam_needle[:3, 3]))
                row["normal_deg"] = math.degrees(normal_angle(result.pose.normal, truth.T_cam_needle[:3, 2]))
                C = getattr(result, "covariance", None)
                if C is not None:  # the error's squared Mahalanobis distance in the stated covariance (5 dof)
                    T = truth.T_cam_needle
                    e = offset(SimpleNamespace(pose=result.pose), CirclePose(T[:3, 3], T[:3, 2], 0.0))
                    try:
                        row["d2"] = float(e @ np.linalg.solve(C, e))
                    except np.linalg.LinAlgError:  # a singular stated covariance states no distance: nan, the
                        pass  # replay goes on (it raised, ending a whole replay)
        self.rows.append(row)
        return row

    def of(self, method: str, sequence: str | None = None) -> list[dict]:
        return [r for r in self.rows if r["method"] == method and (sequence is None or r["sequence"] == sequence)]

    def tracking(self, method: str, sequence: str) -> dict:
        """The shares (%) of frames by state, and tracked among the frames where >= 30 % of the arc is seen (a
        pose reported: tracked, or the first pose of a track; a frame still searching does not count).  A pose
        that leans on the track's prediction (a cut arc; an edge-on pose whose depth the image did not fix
        better than the prediction, ``EdgeOnFit.depth_from_image``) is counted apart too: ``predicted_pct`` of
        all frames, and ``measured_visible_pct``, tracked among the visible frames without those.  A pose of a
        nearly edge-on needle (``edge_on``: its plane fixed by the image, with a larger uncertainty) is counted
        apart as well, measured or predicted: ``edge_on_pct`` of all frames, ``edge_on_visible_pct`` of the
        visible ones.  A band pose (``source`` "band": the band's silhouette alone, no measurement) is neither
        measured nor predicted: ``band_visible_pct`` of the visible frames, and ``tracked_visible_no_band_pct``
        tracked among the visible frames without them."""
        rows = self.of(method, sequence)
        n = max(len(rows), 1)
        count = {s: sum(r["state"] == s for r in rows) for s in (TRACKED, DISCARDED, INIT, LOST)}
        visible = [r for r in rows if r["visible"] >= VISIBLE_SHARE]
        out = {"frames": len(rows), "tracked_pct": 100 * count[TRACKED] / n,
               "discarded_pct": 100 * count[DISCARDED] / n, "init_pct": 100 * count[INIT] / n,
               "not_visible_pct": 100 * count[LOST] / n,
               "truth_visible_frames": len(visible),
               "tracked_visible_pct": 100 * sum(r["has_pose"] for r in visible) / len(visible)
               if visible else math.nan,
               "tracked_visible_no_band_pct": 100 * sum(r["has_pose"] and not _band(r) for r in visible) / len(visible)
               if visible else math.nan,
               "predicted_pct": 100 * sum(r["has_pose"] and r["predicted"] for r in rows) / n,
               "measured_visible_pct": 100 * sum(_measured(r) for r in visible) / len(visible) if visible else math.nan,
               "band_visible_pct": 100 * sum(r["has_pose"] and _band(r) for r in visible) / len(visible)
               if visible else math.nan,
               "edge_on_pct": 100 * sum(r["has_pose"] and r["edge_on"] for r in rows) / n,
               "edge_on_visible_pct": 100 * sum(r["has_pose"] and r["edge_on"] for r in visible) / len(visible)
               if visible else math.nan,
               "truth_not_visible_pct": 100 * sum(r["visible"] < VISIBLE_SHARE for r in rows) / n
               if rows and not math.isnan(rows[0]["visible"]) else math.nan,
               "lost_visible_by_note": lost_by_note(visible)}
        return out

    def accuracy(self, method: str, sequence: str | None = None, *, split: bool = True) -> dict:
        """Median and p90 centre (mm) and normal (deg) errors over the frames with a pose; wrong-normal share;
        the share of the poses with a stated covariance whose error lies beyond its 3-sigma region
        (``beyond_3sigma_pct`` of ``with_covariance``); with ``split`` also the same over the ``measured`` poses,
        over those ``predicted`` (leaning on the track's prediction), over the ``edge_on`` ones (edge fits, band
        poses, partial ones) and over the ``band`` poses and the ``edge_on_partial`` ones (source "edge-on
        partial") apart, and over all but the band poses (``no_band``)."""
        rows = [r for r in self.of(method, sequence) if not math.isnan(r["center_mm"])]
        out = _accuracy(rows)
        if split:
            out["measured"] = _accuracy([r for r in rows if _measured(r)])
            out["predicted"] = _accuracy([r for r in rows if r["predicted"]])
            out["edge_on"] = _accuracy([r for r in rows if r["edge_on"]])
            out["band"] = _accuracy([r for r in rows if _band(r)])
            out["edge_on_partial"] = _accuracy([r for r in rows if r.get("source") == "edge-on partial"])
            out["no_band"] = _accuracy([r for r in rows if not _band(r)])
        return out

    def timing(self, method: str) -> float:
        return describe([r["ms"] for r in self.of(method)])["median"]


def _band(row: dict) -> bool:
    """The row's pose is a band pose (``FrameResult.source``)."""
    return row.get("source") == "band"


def _measured(row: dict) -> bool:
    """The row has a pose the image measured: neither leaning on the prediction nor a band pose."""
    return row["has_pose"] and not row["predicted"] and not _band(row)


def _accuracy(rows: list[dict]) -> dict:
    """The accuracy summary of rows with a graded pose."""
    c = describe([r["center_mm"] for r in rows])
    a = describe([r["normal_deg"] for r in rows])
    wrong = [r["normal_deg"] > WRONG_NORMAL_DEG for r in rows]
    d2 = [r["d2"] for r in rows if not math.isnan(r.get("d2", math.nan))]
    return {"frames": len(rows), "median_center_mm": c["median"], "p90_center_mm": c["p90"],
            "max_center_mm": c["max"], "median_normal_deg": a["median"], "p90_normal_deg": a["p90"],
            "max_normal_deg": a["max"],
            "wrong_normal_pct": 100 * float(np.mean(wrong)) if rows else math.nan,
            "with_covariance": len(d2),
            "beyond_3sigma_pct": 100 * float(np.mean(np.array(d2) > CHI2_5_3SIGMA)) if d2 else math.nan}


def lost_by_note(rows: list[dict]) -> dict[str, int]:
    """Frames without a pose among ``rows``, counted by why (the tracker's note: cut by the border, edge-on,
    gate, off the circle, no track, ...)."""
    out: dict[str, int] = {}
    for r in rows:
        if not r["has_pose"]:
            key = r.get("note") or r["state"]
            out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))
