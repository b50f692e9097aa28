"""Object calibration (paper 002, III-B-2; Sarmadi et al.'s marker-graph method with one camera).

From a video of the pen turned in front of a still camera:

1. per frame, the pose of every marker seen, *both* IPPE solutions kept (a marker's planar ambiguity);
2. for every pair (i, j) seen together, the pairwise transforms ``M_ij = T_j^-1 T_i`` (marker i in marker
   j's frame) of all solution combinations;
3. per pair, the transform that minimises the sum of distances to all of that pair's transforms (a medoid;
   distance = mean displacement of marker i's corners), then the mean of the candidates close to it;
4. a graph weighted by each pair's spread, ``scipy.sparse.csgraph``'s minimum spanning tree, and the marker
   poses composed along the tree from the reference marker;
5. one joint refinement of all marker poses and per-frame pen poses on every corner observation
   (``scipy.optimize.least_squares``, sparse Jacobian, Huber loss), the reference marker held fixed.

The result is a ``PenModel`` in the reference marker's frame.  A video where some markers are never
linked to the reference is refused, naming them and the views that would link them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.geometry import invert, mean_T
from surgapp.sim.pen import square_corners
from surgapp.vision.pnp import PnPError, solve_pnp, solve_pnp_both

from surgapp_dodecapen.pen_model import PenModel, validate
from surgapp.vision.so3 import right_jacobian, skew

#: candidates within this corner displacement (m) of a pair's medoid are averaged into its transform
INLIER_DISTANCE = 0.002
#: observations of markers seen more obliquely than this (deg) stay out of the joint refinement: their
#: corners are biased (0.3-0.9 px measured on rendered markers beyond 50-70 deg against 0.13 px head-on)
MAX_OBLIQUE_DEG = 60.0
MM = 1000.0


@dataclass(frozen=True)
class View:
    """One frame of the calibration video: the markers seen (ids) and their image corners (N, 4, 2) px."""

    ids: tuple[int, ...]
    corners: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """The calibrated model and how it was found."""

    model: PenModel
    reference: int
    tree: tuple[tuple[int, int], ...]  # (parent id, child id) edges of the spanning tree
    pair_counts: dict  # (i, j) -> frames where both were seen
    initial_rms_px: float
    refinement_rms_px: float
    views_used: int


def calibrate(views: list[View], K: np.ndarray, dist: np.ndarray, marker_size: float, dictionary: str, *,
              reference: int | None = None, refine: bool = True) -> Calibration:
    """Marker poses relative to ``reference`` (default: the marker seen most) from ``views``; ConfigError
    when the views cannot link every marker seen to the reference."""
    square = square_corners(marker_size)
    poses = _marker_poses(views, square, K, dist)
    seen = sorted({m for v in poses for m in v})
    if len(seen) < 2:
        raise ConfigError(f"object calibration: the video shows {len(seen)} marker(s); turn the pen so that "
                          "at least two markers are seen together in many frames")
    counts = {m: sum(m in v for v in poses) for m in seen}
    reference = max(seen, key=lambda m: (counts[m], -m)) if reference is None else int(reference)
    if reference not in counts:
        raise ConfigError(f"object calibration: the reference marker {reference} is never seen; seen: {seen}")
    pairs = _pair_transforms(poses, square)
    T_ref_marker, tree = _spanning_tree(seen, pairs, reference)
    frame_T = _frame_poses(views, T_ref_marker, square, K, dist)
    fit = _Refinement(views, frame_T, T_ref_marker, reference, square, K, dist)
    initial = fit.rms()
    if refine:
        fit.solve()
    corners = np.array([(fit.marker_T(m)[:3, :3] @ square.T).T + fit.marker_T(m)[:3, 3] for m in seen])
    model = PenModel(tuple(seen), corners, marker_size, dictionary, None,
                     source=f"object calibration from {len(views)} views, reference marker {reference}",
                     meta={"reference": reference, "refinement_rms_px": fit.rms(), "views": len(views)})
    validate(model, "object calibration")
    return Calibration(model, reference, tree, {k: len(v) for k, v in pairs.items()}, initial, fit.rms(),
                       fit.views_used)


# ---------------------------------------------------------------------------------------------- steps

def _marker_poses(views: list[View], square: np.ndarray, K: np.ndarray, dist: np.ndarray) -> list[dict]:
    """Per view: {marker id: [T_camera_marker of each IPPE solution]}."""
    out = []
    for v in views:
        found = {}
        for m, c in zip(v.ids, v.corners):
            try:
                found[int(m)] = [r.T for r in solve_pnp_both(square, c, K, dist, method="ippe_square", refine=True)]
            except PnPError:
                continue
        out.append(found)
    return out


def _pair_transforms(poses: list[dict], square: np.ndarray) -> dict:
    """{(i, j): (M_ij robust mean, spread m, candidates)} for every pair seen together, i < j."""
    cands: dict[tuple[int, int], list[list[np.ndarray]]] = {}
    for found in poses:
        ids = sorted(found)
        for a, i in enumerate(ids):
            for j in ids[a + 1:]:
                cands.setdefault((i, j), []).append([invert(Tj) @ Ti for Ti in found[i] for Tj in found[j]])
    return {pair: _robust_mean(frames, square) for pair, frames in cands.items()}


def _robust_mean(frames: list[list[np.ndarray]], square: np.ndarray) -> "Pair":
    """The medoid of all candidates (min sum of corner distances), then the mean of those near it.

    "Near" scales with the pair's own noise: three times the median distance from the medoid to the closer
    half of one-candidate-per-frame (at least ``INLIER_DISTANCE`` / 4); that median is the pair's spread."""
    Ms = np.array([M for f in frames for M in f])
    pts = np.einsum("nij,kj->nki", Ms[:, :3, :3], square) + Ms[:, None, :3, 3]  # (n, 4, 3)
    d = np.linalg.norm(pts[:, None] - pts[None, :], axis=3).mean(axis=2)
    medoid = int(np.argmin(d.sum(axis=1)))
    others = np.sort(np.delete(d[medoid], medoid))
    scale = float(np.median(others[:max(1, len(frames) // 2)])) if len(others) else INLIER_DISTANCE
    near = d[medoid] <= max(3 * scale, INLIER_DISTANCE / 4)
    M = mean_T(list(Ms[near]))
    return Pair(M, max(scale, 1e-6), len(frames), int(near.sum()))


@dataclass(frozen=True)
class Pair:
    M: np.ndarray  # marker i in marker j's frame
    spread: float  # m
    frames: int
    inliers: int

    def __len__(self) -> int:
        return self.frames


def _spanning_tree(seen: list[int], pairs: dict, reference: int) -> tuple[dict, tuple]:
    """Marker poses T_ref_marker composed along the minimum spanning tree rooted at the reference."""
    index = {m: k for k, m in enumerate(seen)}
    rows, cols, weights = [], [], []
    for (i, j), pair in pairs.items():
        # weight: the pair's spread, shrinking with the number of frames that support it
        rows.append(index[i]), cols.append(index[j]), weights.append(pair.spread / np.sqrt(pair.inliers))
    n = len(seen)
    graph = coo_matrix((weights, (rows, cols)), shape=(n, n)).tocsr()
    _, labels = connected_components(graph, directed=False)
    unlinked = [m for m in seen if labels[index[m]] != labels[index[reference]]]
    if unlinked:
        linked = [m for m in seen if m not in unlinked]
        raise ConfigError(f"object calibration: markers {unlinked} are never seen together with any of the markers "
                          f"linked to the reference {reference} ({linked}); record views that show one of "
                          f"{unlinked} beside one of {linked} (turn the pen slowly across that edge)")
    tree = minimum_spanning_tree(graph)
    tree = tree + tree.T
    order, parent = breadth_first_order(tree, index[reference], directed=False, return_predecessors=True)
    T = {reference: np.eye(4)}
    edges = []
    for k in order[1:]:
        child, par = seen[k], seen[parent[k]]
        if (child, par) in pairs:
            T_par_child = pairs[(child, par)].M  # child in parent's frame
        else:
            T_par_child = invert(pairs[(par, child)].M)
        T[child] = T[par] @ T_par_child
        edges.append((par, child))
    return T, tuple(edges)


def _frame_poses(views: list[View], T_ref_marker: dict, square: np.ndarray, K: np.ndarray,
                 dist: np.ndarray) -> list[np.ndarray | None]:
    """Each view's pen pose T_camera_ref from all its markers on the initial model (SQPnP + LM)."""
    out = []
    for v in views:
        obj = [(T_ref_marker[m][:3, :3] @ square.T).T + T_ref_marker[m][:3, 3] for m in v.ids if m in T_ref_marker]
        img = [c for m, c in zip(v.ids, v.corners) if m in T_ref_marker]
        if not obj:
            out.append(None)
            continue
        try:
            out.append(solve_pnp(np.concatenate(obj), np.concatenate(img), K, dist, method="sqpnp").T)
        except PnPError:
            out.append(None)
    return out


class _Refinement:
    """Joint bundle adjustment of marker poses (reference fixed) and per-view pen poses on all corners.

    Residuals are in undistorted normalised coordinates scaled by the focal length (pixel units): the
    observed corners are undistorted once with OpenCV, so the model needs no distortion terms.
    """

    def __init__(self, views: list[View], frame_T: list, T_ref_marker: dict, reference: int,
                 square: np.ndarray, K: np.ndarray, dist: np.ndarray) -> None:
        import cv2
        self.markers = [m for m in sorted(T_ref_marker) if m != reference]
        self.reference, self.square, self.f = reference, square, float(np.sqrt(K[0, 0] * K[1, 1]))
        self.T0 = dict(T_ref_marker)
        self.frames = [k for k, T in enumerate(frame_T) if T is not None]
        self.views_used = len(self.frames)
        obs_f, obs_m, obs_xy = [], [], []
        for fi, k in enumerate(self.frames):
            v = views[k]
            for m, c in zip(v.ids, v.corners):
                if m not in T_ref_marker or _oblique_deg(frame_T[k] @ T_ref_marker[m]) > MAX_OBLIQUE_DEG:
                    continue
                xy = cv2.undistortPoints(np.asarray(c, np.float64).reshape(-1, 1, 2), K, dist).reshape(4, 2)
                obs_f.append(fi), obs_m.append(m), obs_xy.append(xy)
        self.obs_f = np.array(obs_f, dtype=int)
        self.obs_m = np.array(obs_m, dtype=int)
        self.obs_xy = np.array(obs_xy)
        slot = {m: k for k, m in enumerate(self.markers)}
        self.obs_slot = np.array([slot.get(m, -1) for m in self.obs_m])
        x_m = [_vec(T_ref_marker[m]) for m in self.markers]
        x_f = [_vec(frame_T[k]) for k in self.frames]
        self.x = np.concatenate(x_m + x_f) if (x_m or x_f) else np.zeros(0)
        self.nm = len(self.markers)

    def marker_T(self, m: int) -> np.ndarray:
        if m == self.reference:
            return np.eye(4)
        k = self.markers.index(m)
        return _mat(self.x[6 * k:6 * k + 6])

    def residuals(self, x: np.ndarray) -> np.ndarray:
        nm = self.nm
        xm = x[:6 * nm].reshape(-1, 6)
        xf = x[6 * nm:].reshape(-1, 6)
        Rm = Rotation.from_rotvec(xm[:, :3]).as_matrix() if nm else np.zeros((0, 3, 3))
        Rf = Rotation.from_rotvec(xf[:, :3]).as_matrix()
        # corners in the pen (reference) frame
        P = np.broadcast_to(self.square, (len(self.obs_m), 4, 3)).copy()
        moved = self.obs_slot >= 0
        s = self.obs_slot[moved]
        P[moved] = np.einsum("nij,kj->nki", Rm[s], self.square) + xm[s, None, 3:] / MM
        C = np.einsum("nij,nkj->nki", Rf[self.obs_f], P) + xf[self.obs_f, None, 3:] / MM
        proj = C[..., :2] / C[..., 2:3]
        return (self.f * (proj - self.obs_xy)).ravel()

    def jacobian(self, x: np.ndarray) -> csr_matrix:
        """The residuals' analytic Jacobian (sparse: each corner depends on its view's and its marker's pose).

        With R(r) the rotation of rotation vector r, d(R(r) p)/dr = -R [p]x Jr(r) (Jr: SO(3)'s right Jacobian)."""
        nm = self.nm
        xm = x[:6 * nm].reshape(-1, 6)
        xf = x[6 * nm:].reshape(-1, 6)
        n = len(self.obs_m)
        Rm = Rotation.from_rotvec(xm[:, :3]).as_matrix() if nm else np.zeros((0, 3, 3))
        Rf = Rotation.from_rotvec(xf[:, :3]).as_matrix()
        Jrm, Jrf = right_jacobian(xm[:, :3]), right_jacobian(xf[:, :3])
        moved = self.obs_slot >= 0
        s = np.where(moved, self.obs_slot, 0)
        S = np.broadcast_to(self.square, (n, 4, 3))
        P = S.copy()
        if nm:
            P[moved] = np.einsum("nij,kj->nki", Rm[s[moved]], self.square) + xm[s[moved], None, 3:] / MM
        R = Rf[self.obs_f]  # (n, 3, 3)
        C = np.einsum("nij,nkj->nki", R, P) + xf[self.obs_f, None, 3:] / MM  # (n, 4, 3)
        z = C[..., 2]
        dproj = np.zeros((n, 4, 2, 3))
        dproj[..., 0, 0] = dproj[..., 1, 1] = self.f / z
        dproj[..., 0, 2] = -self.f * C[..., 0] / z ** 2
        dproj[..., 1, 2] = -self.f * C[..., 1] / z ** 2
        # d C / d frame pose: rotation -R [P]x Jr, translation I / MM
        dC_rf = -np.einsum("nij,nkjl,nlm->nkim", R, skew(P), Jrf[self.obs_f])
        blocks_f = np.concatenate([np.einsum("nkab,nkbc->nkac", dproj, dC_rf),
                                   dproj / MM], axis=3)  # (n, 4, 2, 6)
        rows = np.arange(8 * n).reshape(n, 4, 2)
        cols_f = 6 * nm + 6 * self.obs_f[:, None] + np.arange(6)[None, :]  # (n, 6)
        data = [blocks_f.ravel()]
        r_idx = [np.repeat(rows.reshape(n, 8), 6, axis=1).ravel()]
        c_idx = [np.tile(cols_f, (1, 8)).reshape(n, 8, 6).ravel() if False else
                 np.broadcast_to(cols_f[:, None, :], (n, 8, 6)).ravel()]
        if nm and moved.any():
            o = np.flatnonzero(moved)
            RmRs = Rm[s[o]]
            dP_rm = -np.einsum("nij,kjl,nlm->nkim", RmRs, skew(self.square), Jrm[s[o]])  # (o, 4, 3, 3)
            dC_rm = np.einsum("nij,nkjl->nkil", R[o], dP_rm)
            dC_tm = np.broadcast_to(R[o][:, None] / MM, (len(o), 4, 3, 3))
            blocks_m = np.concatenate([np.einsum("nkab,nkbc->nkac", dproj[o], dC_rm),
                                       np.einsum("nkab,nkbc->nkac", dproj[o], dC_tm)], axis=3)
            cols_m = 6 * s[o][:, None] + np.arange(6)[None, :]
            data.append(blocks_m.ravel())
            r_idx.append(np.repeat(rows[o].reshape(len(o), 8), 6, axis=1).ravel())
            c_idx.append(np.broadcast_to(cols_m[:, None, :], (len(o), 8, 6)).ravel())
        return coo_matrix((np.concatenate(data), (np.concatenate(r_idx), np.concatenate(c_idx))),
                          shape=(8 * n, len(x))).tocsr()

    def solve(self) -> None:
        """Levenberg-Marquardt on the analytic Jacobian (dense: converges in a few steps where the sparse
        trust-region solver needed hundreds), then once more without the views of markers whose corners
        fit worst (beyond 4x the median corner residual, at least 1 px): occluded or blurred detections."""
        for rejection in (False, True):
            if rejection:
                r = np.linalg.norm(self.residuals(self.x).reshape(-1, 4, 2), axis=2).max(axis=1)
                keep = r <= max(1.0, 4 * float(np.median(r)))
                if keep.all():
                    return
                self._keep(keep)
            fit = least_squares(self.residuals, self.x, jac=lambda x: self.jacobian(x).toarray(), method="lm",
                                xtol=1e-10, ftol=1e-10, max_nfev=100)
            self.x = fit.x

    def _keep(self, keep: np.ndarray) -> None:
        self.obs_f, self.obs_m, self.obs_xy, self.obs_slot = (a[keep] for a in
                                                              (self.obs_f, self.obs_m, self.obs_xy, self.obs_slot))

    def rms(self) -> float:
        r = self.residuals(self.x).reshape(-1, 2)
        return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) if len(r) else float("nan")


def _oblique_deg(T_camera_marker: np.ndarray) -> float:
    """Angle (deg) between a marker's normal and the ray from it to the camera."""
    t = T_camera_marker[:3, 3]
    return float(np.degrees(np.arccos(np.clip(-T_camera_marker[:3, 2] @ t / np.linalg.norm(t), -1, 1))))


def _vec(T: np.ndarray) -> np.ndarray:
    """A pose as the refinement's parameters: rotation vector (rad) and translation in mm (so that both
    parts have similar magnitudes: the trust region then converges in tens of steps, not hundreds)."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3] * MM])


def _mat(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    T[:3, 3] = x[3:] / MM
    return T


def corner_errors(model: PenModel, true_corners: dict[int, np.ndarray]) -> dict[int, float]:
    """Per marker, the largest corner distance (m) to the true corners after the best rigid alignment of all
    corners (a model's frame is arbitrary; its shape is what tracking depends on)."""
    from surgapp.geometry import umeyama_fit
    ids = [m for m in model.ids if m in true_corners]
    src = np.concatenate([model.marker_corners(m) for m in ids])
    dst = np.concatenate([true_corners[m] for m in ids])
    T = umeyama_fit(src, dst).T
    moved = src @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(moved - dst, axis=1).reshape(-1, 4).max(axis=1)
    return {m: float(e) for m, e in zip(ids, err)}
