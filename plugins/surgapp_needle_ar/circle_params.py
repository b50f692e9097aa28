"""The five parameters a needle pose states its uncertainty in, and their 3-sigma region.

A circle pose has no in-plane angle: 5 dof, the centre (m) and the normal's small rotation (rad) about
``plane_basis(normal)``'s u, v.  Band poses, edge-on fits, cut arcs' ends fits, the tracks' predictions and
``FrameResult.covariance`` state their 5x5 covariances in them; ``offset`` reads a pose in them about a reference,
``CHI2_5_3SIGMA`` bounds a 3-sigma region of them.  One home for what the modules that state and judge those
covariances share (band_pose, continuity, evaluation, tracking).
"""

from __future__ import annotations

import numpy as np

from surgapp.vision.circle_pose import CirclePose, cross3, plane_basis

CHI2_5_3SIGMA = 18.2  # the squared Mahalanobis distance (5 dof) of a 3-sigma (99.73 %) region (chi-square's quantile:
# 18.21): a pose with a stated covariance whose error lies beyond it is "beyond 3 sigma"


def offset(ref, pose: CirclePose) -> np.ndarray:
    """The 5-vector of ``pose`` about ``ref`` (anything with a ``pose``: a band pose, a prediction) in these
    parameters: the centre's offset (m) and the small rotation (rad, about ``plane_basis(ref.pose.normal)``'s u, v)
    taking its normal to ``pose``'s (normals as lines)."""
    n0 = ref.pose.normal / np.linalg.norm(ref.pose.normal)
    u0, v0 = plane_basis(n0)
    n = pose.normal / np.linalg.norm(pose.normal)
    n = n if n @ n0 >= 0 else -n
    w = cross3(n0, n)
    return np.concatenate([pose.center - ref.pose.center, [w @ u0, w @ v0]])
