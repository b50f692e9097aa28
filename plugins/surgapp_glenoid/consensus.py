"""Consensus-based localisation performance prediction at one camera position (paper 001, III-E, III-F).

R = n_a / n_f: n_a the frames whose pose the SVM predicts accurate, n_f the frames on which pose
estimation was *attempted* -- every frame captured at the position, whether or not the pipeline
returned a pose (a frame without a pose counts against R, as it should: it did not localise).
A position where no frame gave a pose at all has R undefined (NaN, ``defined=False``); it is
reported as such (the paper's white squares in Fig. 4) and treated as failing by navigation.
Navigation ranks positions by R, ties by the mean SVM decision function over the returned poses
(navigation.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class ConsensusResult:
    R: float               # n_a / n_f; NaN when undefined
    n_a: int               # frames predicted accurate
    n_f: int               # frames where pose estimation was attempted
    n_poses: int           # frames that returned a pose
    mean_decision: float   # mean SVM decision over the returned poses (NaN when none)

    @property
    def defined(self) -> bool:
        return self.n_poses > 0

    def passes(self, threshold: float) -> bool:
        """R >= threshold; an undefined R never passes."""
        return self.defined and self.R >= threshold


def consensus_ratio(predicted_labels: Sequence[int], attempted: Sequence[bool] | None = None,
                    decision: Sequence[float] | None = None) -> ConsensusResult:
    """Consensus of the frames at one position.

    ``predicted_labels`` per frame: 1 predicted accurate, 0 predicted inaccurate, -1 no pose returned.
    ``attempted`` per frame (default: all): False for a frame that was never captured (position not
    reached), which then counts in neither n_f nor n_a.  ``decision`` per frame: the SVM decision
    function (ignored where there is no pose) for the tie-break.
    """
    labels = np.asarray(predicted_labels, dtype=int).ravel()
    if np.any((labels < -1) | (labels > 1)):
        raise ValueError("predicted labels must be 1 (accurate), 0 (inaccurate) or -1 (no pose)")
    att = np.ones(len(labels), bool) if attempted is None else np.asarray(attempted, dtype=bool).ravel()
    if len(att) != len(labels):
        raise ValueError(f"{len(labels)} labels but {len(att)} attempted flags")
    has_pose = att & (labels >= 0)
    n_f = int(att.sum())
    n_a = int((att & (labels == 1)).sum())
    n_poses = int(has_pose.sum())
    mean_decision = math.nan
    if decision is not None and n_poses:
        dec = np.asarray(decision, dtype=float).ravel()
        if len(dec) != len(labels):
            raise ValueError(f"{len(labels)} labels but {len(dec)} decision values")
        mean_decision = float(np.nanmean(dec[has_pose])) if np.any(np.isfinite(dec[has_pose])) else math.nan
    R = n_a / n_f if n_poses else math.nan
    return ConsensusResult(R=R, n_a=n_a, n_f=n_f, n_poses=n_poses, mean_decision=mean_decision)

