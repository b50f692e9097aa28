"""ArUco marker and board detection and pose estimation (OpenCV 5), free of any plugin or device state.

Single markers are solved with SOLVEPNP_IPPE_SQUARE (``surgapp.vision.pnp.solve_pnp_both``), which returns
both solutions of the planar ambiguity with their reprojection errors: a marker seen nearly front-on at a
distance has two poses that explain the image almost equally well (the ratio of the errors near 1).
Boards are solved from all their points (``matchImagePoints`` + ``solvePnP``), which removes that ambiguity.
``FrameDetector`` does all of it for one image; it is what the markers plugin calls per frame.

``detect_board`` finds any one board of ``surgapp.vision.boards`` (chessboard, ChArUco, circle grid, ArUco
grid or single marker) and returns its points with their ids: what calibration and pose code consume.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from surgapp.vision.boards import BoardSpec
from surgapp.vision.pnp import PnPError, solve_pnp, solve_pnp_both

MIN_BOARD_POINTS = 6


@dataclass(frozen=True)
class MarkerPose:
    """One detected marker: its image corners (4x2, TL TR BR BL) and ``T_camera_marker``."""

    id: int
    corners: np.ndarray
    T: np.ndarray
    reprojection_px: float  # RMS over the 4 corners (per corner, as calibrateCamera's), best solution
    ambiguity: float  # best / second-best reprojection error, in [0, 1]; near 1 = ambiguous
    T_alternative: np.ndarray | None  # the other IPPE solution


@dataclass(frozen=True)
class BoardPose:
    """One detected board: ``T_camera_board``, its matched points and RMS reprojection error."""

    name: str
    T: np.ndarray
    object_points: np.ndarray  # (N, 3)
    image_points: np.ndarray  # (N, 2)
    reprojection_px: float
    marker_ids: np.ndarray  # ids of the board's markers seen


REFINEMENTS = ("edges", "subpix", "contour", "none")


def make_detector(dictionary: cv2.aruco.Dictionary, refine: str = "edges") -> cv2.aruco.ArucoDetector:
    """An ArucoDetector with OpenCV's corner refinement for ``subpix`` | ``contour`` | ``none``.

    ``edges`` starts from ``subpix``; ``detect`` then re-fits each corner from the marker's edges
    (:func:`refine_corners_on_edges`).
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {"none": cv2.aruco.CORNER_REFINE_NONE,
                                     "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "edges": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "contour": cv2.aruco.CORNER_REFINE_CONTOUR}[refine]
    return cv2.aruco.ArucoDetector(dictionary, params)


def marker_object_points(length: float) -> np.ndarray:
    """The 4 corners (TL, TR, BR, BL) of a marker of side ``length`` in its frame (centre, x right, y up, z out)."""
    h = length / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64)


def detect(detector: cv2.aruco.ArucoDetector, gray: np.ndarray, *, edges: bool = False, K: np.ndarray | None = None,
           dist: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray, list]:
    """Marker corners (list of 4x2 float arrays), ids (N,) int, and rejected candidates.

    With ``edges`` each marker's corners are re-fitted from its four edges (``K``/``dist`` let the fit
    straighten lens distortion first).
    """
    corners, ids, rejected = detector.detectMarkers(gray)
    ids = np.zeros(0, dtype=np.int32) if ids is None else ids.reshape(-1).astype(np.int32)
    out = [c.reshape(4, 2).astype(np.float64) for c in corners]
    if edges:
        out = [refine_corners_on_edges(gray, c, K, dist) for c in out]
    return out, ids, list(rejected)


# corner k's edge runs to corner k + 1; the edge into it from corner k - 1 (index arrays: a list is converted per use)
_NEXT, _PREV = np.array([1, 2, 3, 0]), np.array([3, 0, 1, 2])
_LOOSE = 0.25 * np.eye(8)  # the covariance (px^2) given to corners an edge fit left as they were
_CORNERS = np.arange(4)
_ACROSS = np.linspace(-1.0, 1.0, 17)  # across-edge sample offsets (of the half width): symmetric, 17 samples
# debias profile stations in cells along each site's inward line: white outside, black border, outer edge, inner edge
_EDGE = np.linspace(-0.2, 0.2, 17)
_T_PROFILE = np.concatenate([[-0.45, -0.35, -0.25, 1.25, 1.35, 1.45], [0.35, 0.45, 0.55, 0.65], _EDGE, 1 + _EDGE])


@functools.lru_cache(maxsize=64)
def _along(n: int) -> np.ndarray:
    """``n`` stations over 12-88 % of an edge (clear of the corners)."""
    return np.linspace(0.12, 0.88, n)


def refine_corners_on_edges(gray: np.ndarray, corners: np.ndarray, K: np.ndarray | None = None,
                            dist: np.ndarray | None = None) -> np.ndarray:
    """A marker's 4 corners as the intersections of lines fitted to sub-pixel points on its 4 edges.

    Written here because OpenCV's refinements are biased on a marker's L-shaped corners (measured on
    exactly rendered images: ``cornerSubPix`` ~0.2 px inward, ``CORNER_REFINE_CONTOUR`` ~0.7 px), which
    costs about 1 degree at 0.3 m.  Edge points are half-level crossings (``_edge_crossings``), the lines
    total least squares (``_fit_lines``), as for chessboard corners.  Returns the input corners when an
    edge has too little contrast to fit.  ``refine_markers_on_edges`` does many markers in one pass.
    """
    return refine_markers_on_edges(gray, np.asarray(corners, dtype=np.float64).reshape(1, 4, 2), K, dist)[0]


def refine_markers_on_edges(gray: np.ndarray, corners: np.ndarray, K: np.ndarray | None = None,
                            dist: np.ndarray | None = None, *, max_samples: int = 60,
                            max_move_px: float = 3.0, return_covariance: bool = False,
                            return_fitted: bool = False) -> np.ndarray | tuple[np.ndarray, ...]:
    """``refine_corners_on_edges`` for M markers at once (corners (M, 4, 2) -> (M, 4, 2)), vectorised over
    all their edges (one image sampling, one line fit with every edge's points in one row, which keeps the
    per-frame cost of a tracker low); ``max_samples`` caps the points per edge (about one every 2 px of the
    longest edge).  A marker whose edges cannot be fitted, or whose fit moves a corner more than
    ``max_move_px``, keeps its input corners.

    With ``return_covariance`` also each marker's corner covariance (M, 8, 8) px^2 (x0 y0 x1 y1 ...): every
    line's offset and angle uncertainty from the scatter of its own edge points about it, carried to the two
    corners it passes through, so the corners of a marker are correlated as their shared lines make them
    (``_corner_covariance``).  Markers that keep their input corners get (0.5 px)^2 per coordinate."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    M = len(c)
    if M == 0:
        return c.copy()
    # points as complex x + iy: half the numpy calls for the same geometry (their overhead is the cost here)
    z = c[..., 0] + 1j * c[..., 1]
    lo, hi = c.reshape(-1, 2).min(axis=0), c.reshape(-1, 2).max(axis=0)
    x0, y0 = max(int(lo[0]) - 8, 0), max(int(lo[1]) - 8, 0)
    img = gray[y0:int(hi[1]) + 10, x0:int(hi[0]) + 10].astype(np.float32)  # only the markers' neighbourhood
    d = (z[:, _NEXT] - z).ravel()  # edge k runs from corner k to corner k + 1
    lengths = np.abs(d)
    n_along = min(max(int(lengths.max() / 2), 6), max(max_samples, 6))
    P, ok = _crossings_along(img, z.ravel() - complex(x0, y0), d, lengths, n_along)
    P += complex(x0, y0)
    undistort = K is not None and dist is not None and np.any(np.asarray(dist) != 0)
    if undistort:
        xy = cv2.undistortPoints(P.view(np.float64).reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        P = (xy[:, 0] + 1j * xy[:, 1]).reshape(P.shape)
    centre, direction, stats = _fit_rows(P, ok)
    centre, direction = centre.reshape(M, 4), direction.reshape(M, 4)
    # Corner k is where edge k - 1 (into it) meets edge k (out of it).
    p, u, q, v = centre[:, _PREV], direction[:, _PREV], centre, direction
    det = (u.conjugate() * v).imag
    parallel = np.abs(det) < 1e-6
    zc = p + ((q - p).conjugate() * v).imag / np.where(parallel, 1.0, det) * u
    out = np.stack([zc.real, zc.imag], axis=-1)
    if undistort:
        normalised = cv2.undistortPoints(out.reshape(-1, 1, 2), K, None).reshape(-1, 2)
        out = cv2.projectPoints(np.column_stack([normalised, np.ones(len(normalised))]), np.zeros(3), np.zeros(3),
                                K, dist)[0].reshape(M, 4, 2)
    bad = (lengths.reshape(M, 4) < 8) | (ok.sum(axis=1).reshape(M, 4) < 4) | parallel
    good = ~bad.any(axis=1) & (np.abs(out - c).reshape(M, 8).max(axis=1) <= max_move_px)  # far: occlusion, blur
    refined = np.where(good[:, None, None], out, c)
    if not return_covariance:
        return (refined, good) if return_fitted else refined
    cov = _corner_covariance(zc, centre, direction, *(x.reshape(M, 4) for x in stats))[0]
    cov = np.where(good[:, None, None], cov, _LOOSE)
    return (refined, cov, good) if return_fitted else (refined, cov)


def corner_line_jacobian(corners: np.ndarray) -> np.ndarray:
    """(M, 8, 4): how each marker's corners (x0 y0 x1 y1 ...) move when one of its four edge lines (edge k from
    corner k to k + 1) moves by 1 px along its normal (a shift shared by the edge's two corners: what makes a
    marker's corners correlated when they are intersections of fitted lines)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    z = c[..., 0] + 1j * c[..., 1]
    e = z[:, _NEXT] - z
    gA, gB = _line_gains(e / np.maximum(np.abs(e), 1e-12))
    G = np.zeros((len(c), 4, 4), dtype=np.complex128)
    k = _CORNERS
    G[:, k, _PREV], G[:, k, k] = gA, gB
    return np.stack([G.real, G.imag], axis=2).reshape(len(c), 8, 4)


def _line_gains(direction: np.ndarray, det: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How corner k (x + iy), where line k - 1 meets line k (unit directions (M, 4) complex), moves per px the
    line into it (gA) or out of it (gB) moves along its normal, the other line staying put; ``det`` the
    lines' cross products Im(conj(d_(k-1)) d_k) when the caller has them (already kept off zero)."""
    dA = direction[:, _PREV]
    if det is None:
        det = (dA.conjugate() * direction).imag
        det = np.where(np.abs(det) < 1e-6, 1e-6, det)
    return direction / det, -dA / det


def _corner_covariance(zc: np.ndarray, centre: np.ndarray, direction: np.ndarray, sigma2: np.ndarray,
                       n: np.ndarray, ss: np.ndarray, det: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 8, 8) covariance of corners ``zc`` (M, 4) complex, each the intersection of line k - 1 and line k
    (centres, unit directions (M, 4) complex), from each line's point scatter ``sigma2`` (px^2), point count
    ``n`` and sum of squared positions along it ``ss``: its offset varies by sigma2 / n, its angle about its
    centre by sigma2 / ss (independent).  A line moved by e (along its normal) at a corner moves the corner by
    e g, g solving the other line's staying put; corner k = g_A e_(k-1) + g_B e_k, e = offset + s angle.
    Also the corners' line Jacobian (M, 8, 4) (``corner_line_jacobian``, of these lines); ``det`` as for
    ``_line_gains``."""
    M = len(zc)
    gA, gB = _line_gains(direction, det)
    dA = direction[:, _PREV]
    # G[m, j, k]: corner k (x + iy) per line offset (j = 0-3) and angle (4-7); its float view is (M, 8, 8) with
    # columns x0 y0 x1 y1 ...: the transposed Jacobian, no copy
    G = np.zeros((M, 8, 4), dtype=np.complex128)
    k = _CORNERS
    G[:, _PREV, k], G[:, 4 + _PREV, k] = gA, gA * ((zc - centre[:, _PREV]) * dA.conjugate()).real
    G[:, k, k], G[:, 4 + k, k] = gB, gB * ((zc - centre) * direction.conjugate()).real
    Gt = G.view(np.float64)  # (M, 8, 8): [line parameter, corner coordinate]
    var = np.empty((M, 8))
    var[:, :4], var[:, 4:] = sigma2 / n, sigma2 / np.maximum(ss, 1e-9)
    return Gt.transpose(0, 2, 1) @ (var[:, :, None] * Gt), Gt[:, :4].transpose(0, 2, 1)


def marker_bits(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """The (n, n) bits of a marker in its own orientation (row 0 at its top edge; 1 = white)."""
    # the byte list is (bytes, 4 rotations); OpenCV reads it as one row of 4-channel bytes
    return cv2.aruco.Dictionary.getBitsFromByteList(dictionary.bytesList[marker_id][None], dictionary.markerSize)


def marker_bit_errors(gray: np.ndarray, corners: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """How many of each marker's (n + 2)^2 cells (its black border and its n x n bits) read on the wrong side of
    the level halfway between its white and black cells, sampled at the cell centres through the homography of
    its corners (M, 4, 2) in its own orientation; ``bits`` (M, n, n) (``marker_bits``).  A marker with under 20
    grey levels between its white and black cells counts every cell wrong.  What a tracker uses to check that a
    marker is where, and which, it expects without running detection."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    M, n = len(c), np.asarray(bits).shape[-1]
    if M == 0:
        return np.zeros(0, dtype=np.int64)
    inner, uv = _cell_grid(n)
    z = c[..., 0] + 1j * c[..., 1]
    UV1 = np.broadcast_to(np.vstack([uv.T / (n + 2), np.ones(len(uv))]), (M, 3, len(uv)))
    values = _sample(gray, _through_quads(z, UV1))
    return _bit_errors(values, np.asarray(bits).reshape(M, n * n), inner)


def _bit_errors(values: np.ndarray, bits: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """``marker_bit_errors`` from the cells' grey values (M, (n + 2)^2) and the bits (M, n * n) of the inner
    cells ``inner``."""
    M, cells = values.shape
    white = np.zeros((M, cells), dtype=bool)
    white[:, inner] = bits.astype(bool)
    w_level = (values * white).sum(axis=1) / np.maximum(white.sum(axis=1), 1)
    b_level = (values * ~white).sum(axis=1) / np.maximum((~white).sum(axis=1), 1)
    wrong = ((values >= ((w_level + b_level) / 2)[:, None]) != white).sum(axis=1)
    return np.where(w_level - b_level >= 20, wrong, cells)


@functools.lru_cache(maxsize=16)
def _cell_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The inner n x n cells' indices among a marker's (n + 2)^2 cells (row-major), and every cell's centre
    ((n + 2)^2, 2) (u across, v down, in cells)."""
    j, i = np.meshgrid(np.arange(n + 2), np.arange(n + 2))
    inner = ((i >= 1) & (i <= n) & (j >= 1) & (j <= n)).ravel()
    return np.flatnonzero(inner), np.stack([j.ravel() + 0.5, i.ravel() + 0.5], axis=-1)


@dataclass(frozen=True)
class MarkerFit:
    """Markers' corners fitted on their edges in one image (``fit_markers``), each marker's row:
    ``corners`` (M, 4, 2) px (the input corners where not ``fitted``), ``covariance`` (M, 8, 8) px^2 (x0 y0 x1 y1
    ...), ``fitted`` (M,) whether the edges were found and moved no corner more than the limit, ``bit_errors``
    (M,) cells read wrong (``marker_bit_errors``), ``delta`` (M,) the edge shift corrected, px (NaN: not
    measured), ``delta_var`` (M,) its variance, ``line_jacobian`` (M, 8, 4) (``corner_line_jacobian`` of the
    fitted lines).  ``bit_errors`` is None and ``delta`` the one given when the fit was told the shift."""

    corners: np.ndarray
    covariance: np.ndarray
    fitted: np.ndarray
    bit_errors: np.ndarray | None
    delta: np.ndarray
    delta_var: np.ndarray
    line_jacobian: np.ndarray
    moved_px: np.ndarray


def fit_markers(gray: np.ndarray, corners: np.ndarray, bits: np.ndarray, K: np.ndarray | None = None,
                dist: np.ndarray | None = None, *, max_samples: int = 16, max_move_px: float = 3.0,
                debias: bool = True, shift: tuple[np.ndarray, np.ndarray] | None = None) -> MarkerFit:
    """``refine_markers_on_edges`` (with covariance), ``marker_bit_errors`` and ``debias_marker_corners`` in one
    pass for markers whose corners (M, 4, 2) are known to a pixel or two (a tracker's prediction, or detected
    corners) and whose ids are known (``bits`` (M, n, n), ``marker_bits``): two image samplings in all (the
    edges; then the border sites and the cells, through each marker's fitted corners), the results as
    ``MarkerFit``.  Corners must be in the markers' own orientation (TL TR BR BL) as seen from the front, so the
    bright side of every outer edge is known (outside).  ``gray`` may be the BGR frame (or a crop): only the
    samples are converted to grey (``_remap_grey``).  Written for trackers: the separate functions cost
    three times the numpy calls, which is what a frame's time goes to.  With ``shift`` (each marker's edge
    shift (M,) px and its variance (M,), e.g. measured on an earlier frame: it is the imaging's, not the
    pose's) the second sampling is skipped: no bits are read and that shift is applied.  With a lens (``dist``)
    the lines are fitted on undistorted points, so the corner covariance and line Jacobian are in undistorted
    pixels while the corners come back distorted: to first order the same where the lens's local scale is ~1
    (a pose's covariance near the image's edge under strong distortion is off by that scale)."""
    c = np.ascontiguousarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    bits = np.asarray(bits)
    M = len(c)
    if M == 0:
        z0 = np.zeros(0)
        return MarkerFit(c.copy(), np.zeros((0, 8, 8)), z0.astype(bool), z0.astype(np.int64), z0, z0, np.zeros((0, 8, 4)),
                         z0)
    z = c.view(np.complex128).reshape(M, 4)
    (lx, ly), (hx, hy) = c.reshape(-1, 2).min(axis=0).tolist(), c.reshape(-1, 2).max(axis=0).tolist()
    x0, y0 = max(int(lx) - 8, 0), max(int(ly) - 8, 0)
    img = gray[y0:int(hy) + 10, x0:int(hx) + 10]
    if img.ndim == 2:  # grey: sampled as float (a BGR image's samples are weighed to float by ``_remap_grey``)
        img = img.astype(np.float32)
    o = complex(x0, y0)
    d = (z[:, _NEXT] - z).ravel()
    lengths = np.abs(d)
    T = min(max(int(lengths.max() / 2), 6), max(max_samples, 6))
    undistort = K is not None and dist is not None and np.any(np.asarray(dist) != 0)
    if undistort:  # the crossings as points, straightened, and fitted in the image
        P, ok = _crossings_along(img, z.ravel() - o, d, lengths, T, dark_inside=True)
        xy = cv2.undistortPoints((P + o).view(np.float64).reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        centre, direction, stats = _fit_rows((xy[:, 0] + 1j * xy[:, 1]).reshape(P.shape), ok)
    else:  # the crossings' offsets from the stations, fitted along each edge
        v, ok = _crossings_along(img, z.ravel() - o, d, lengths, T, dark_inside=True, offsets=True)
        centre, direction, stats = _fit_offsets(v, ok, z.ravel(), d, lengths, -1j * d / np.maximum(lengths, 1e-9))
    centre, direction = centre.reshape(M, 4), direction.reshape(M, 4)
    p, u, q, v = centre[:, _PREV], direction[:, _PREV], centre, direction
    det = (u.conjugate() * v).imag
    parallel = np.abs(det) < 1e-6
    det = np.where(parallel, 1e-6, det)
    zc = p + ((q - p).conjugate() * v).imag / det * u
    if undistort:
        xy = np.stack([zc.real, zc.imag], axis=-1).reshape(-1, 1, 2)
        nd = cv2.undistortPoints(xy, K, None).reshape(-1, 2)
        xy = cv2.projectPoints(np.column_stack([nd, np.ones(len(nd))]), np.zeros(3), np.zeros(3), K, dist)[0]
        zc_image = (xy[:, 0, 0] + 1j * xy[:, 0, 1]).reshape(M, 4)
    else:
        zc_image = zc
    moved = np.abs(zc_image - z).max(axis=1)
    fitted = ~(((lengths < 8) | (stats[1] < 4)).reshape(M, 4) | parallel).any(axis=1) & (moved <= max_move_px)
    zf = np.where(fitted[:, None], zc_image, z)
    cov, G = _corner_covariance(zc, centre, direction, *(x.reshape(M, 4) for x in stats), det=det)
    cov = np.where(fitted[:, None, None], cov, _LOOSE)
    if shift is not None:
        delta, var = (np.asarray(x, dtype=np.float64) for x in shift)
        bit_errors = None
    else:  # the second sampling: each marker's border sites (edge shift) and cell centres (bits) at its corners
        bit_errors, delta, measured, var = _borders(gray, zf, bits, debias)
        if delta is None:
            return MarkerFit(np.stack([zf.real, zf.imag], axis=-1), cov, fitted, bit_errors, np.full(M, np.nan),
                             np.zeros(M), G, moved)
    move, g = _shift_moves(zf, delta, front=True)
    out = (zf + move).view(np.float64).reshape(M, 4, 2)
    return MarkerFit(out, cov + var[:, None, None] * g[:, :, None] * g[:, None, :], fitted, bit_errors,
                     delta if shift is not None else measured, var, G, moved)


def measure_marker_borders(gray: np.ndarray, corners: np.ndarray,
                           bits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``fit_markers``' second sampling on its own, at corners (M, 4, 2) already fitted (in the markers' own
    orientation; ``bits`` (M, n, n)): each marker's cells read wrong (``marker_bit_errors``) and the edge shift
    measured on its border (``debias_marker_corners``): the shift to apply (M,) px (the others' mean where a
    marker has too few sites), the measured one (NaN there) and its variance.  What a tracker that fits a pose
    straight on the edges (``surgapp.vision.edge_pose``) reads now and then to check the markers and to
    correct their edges."""
    c = np.ascontiguousarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    bit_errors, shift, measured, var = _borders(gray, c.view(np.complex128).reshape(-1, 4), np.asarray(bits), True)
    if shift is None:
        nan = np.full(len(c), np.nan)
        return bit_errors, np.zeros(len(c)), nan, np.zeros(len(c))
    return bit_errors, shift, measured, var


def _borders(gray: np.ndarray, z: np.ndarray, bits: np.ndarray, debias: bool) -> tuple:
    """Bit errors, and (shift, measured, variance) of the edge shift or three Nones (no sites, or not ``debias``),
    of markers at corners z (M, 4) complex: one sampling of their border sites and cell centres."""
    M, n = len(z), bits.shape[-1]
    UV1, valid, inner = _marker_stations(np.ascontiguousarray(bits, dtype=np.uint8).tobytes(), M, n)
    xy = _through_quads(z, UV1)
    prof = _sample(gray, xy)
    bit_errors = _bit_errors(prof[:, -(n + 2) ** 2:], bits.reshape(M, n * n), inner)
    if not debias or not valid.any():
        return bit_errors, None, None, None
    return (bit_errors, *_edge_shift(prof, xy, valid))


def debias_marker_corners(gray: np.ndarray, corners: np.ndarray, bits: np.ndarray, *,
                          min_sites: int = 3, max_delta_px: float = 0.6,
                          covariance: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Corners corrected for the imaging's edge shift, measured on each marker's own black border.

    A monotonic but non-linear intensity response (a camera's gamma, a renderer's filtering) or a symmetric
    ink spread moves every half-level edge towards its dark (or bright) side by the same ``delta`` px: the
    outer square of a black-bordered marker shrinks (grows) by ``delta`` on each side, which alone biases
    its pose's depth by ``delta`` / (half its width) — 0.1 px is 0.8 mm at 0.5 m for a 20 mm marker.
    Where a white bit touches the border, the border's inner edge moves the opposite way, so the border,
    one cell wide by design, is measured ``2 delta`` too thin; against the cell predicted from the (shifted)
    outer corners it is (5/3) ``delta`` off, which gives ``delta``.  Each edge line is then moved out by
    ``delta``.  ``corners`` (M, 4, 2) in the markers' own orientation, ``bits`` (M, n, n) (``marker_bits``);
    returns the corrected corners and ``delta`` (M,) px, each marker's mean over its sites (sites beyond
    ``max_delta_px`` are not counted; NaN where fewer than ``min_sites`` sites remain: those markers take the
    others' mean, or stay as they are).  With ``covariance`` (M, 8, 8) px^2 of the input corners, also the
    corrected corners' covariance: plus each marker's shift variance (its sites' scatter / their number; the
    others' mean for a marker taking their mean) along the direction the shift moves its 8 coordinates.
    Hand-written: OpenCV's refinements assume a linear response and have no such correction.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    bits = np.asarray(bits)
    M, n = len(c), bits.shape[-1]
    bits = bits.reshape(M, n, n)
    if M == 0:
        return (c.copy(), np.zeros(0)) + (() if covariance is None else (np.zeros((0, 8, 8)),))
    UV1, valid, _ = _marker_stations(np.ascontiguousarray(bits, dtype=np.uint8).tobytes(), M, n)
    if not valid.any():
        return (c.copy(), np.full(M, np.nan)) + (() if covariance is None else (np.asarray(covariance),))
    z = c[..., 0] + 1j * c[..., 1]
    xy = _through_quads(z, UV1)
    prof = _sample(gray, xy)
    shift, delta, var = _edge_shift(prof, xy, valid, min_sites=min_sites, max_delta_px=max_delta_px)
    move, g = _shift_moves(z, shift)
    out = c + np.stack([move.real, move.imag], axis=-1)
    if covariance is None:
        return out, delta
    return out, delta, np.asarray(covariance) + var[:, None, None] * g[:, :, None] * g[:, None, :]


def _through_quads(z: np.ndarray, UV1: np.ndarray) -> np.ndarray:
    """Image points (M, P, 2) float32 of homogeneous unit-square coordinates UV1 (M, 3, P) (u right, v down,
    0..1 across each marker; third row ones) through the homography of each marker's corners z (M, 4)
    complex (TL TR BR BL): the square-to-quad map in closed form (Heckbert), one product for all markers."""
    z0, z1, z2, z3 = z[:, 0], z[:, 1], z[:, 2], z[:, 3]
    s, d1, d2 = z0 - z1 + z2 - z3, z1 - z2, z3 - z2
    den = (d1.conjugate() * d2).imag
    g, h = (s.conjugate() * d2).imag / den, (d1.conjugate() * s).imag / den
    A, B = z1 - z0 + g * z1, z3 - z0 + h * z3
    H = np.stack([A.real, B.real, z0.real, A.imag, B.imag, z0.imag, g, h, np.ones(len(z))], axis=-1)
    X = H.reshape(-1, 3, 3) @ UV1
    return (X[:, :2] / X[:, 2:]).transpose(0, 2, 1).astype(np.float32)


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear grey values (float64, xy.shape[:-1]) at image points xy (..., 2) float32, in one remap, from a
    grey or a BGR image (``_remap_grey``)."""
    return _remap_grey(image, np.ascontiguousarray(xy).reshape(1, -1, 2)).reshape(xy.shape[:-1]).astype(np.float64)


def _remap_grey(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``cv2.remap`` (bilinear, border replicated) of a grey image at points xy (1, N, 2) float32: (N,) in the
    image's type; of a BGR image its grey values as ``cv2.COLOR_BGR2GRAY`` weighs the channels (float64): a
    tracker samples a few thousand points of the frame and need not convert the whole region to grey (0.1-0.3 ms
    for a pen at 0.15 m)."""
    out = cv2.remap(image, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3) @ _BGR_TO_GREY if image.ndim == 3 else out.reshape(-1)


_BGR_TO_GREY = np.array([0.114, 0.587, 0.299])


def _edge_shift(prof: np.ndarray, xy: np.ndarray, valid: np.ndarray, *, min_sites: int = 3,
                max_delta_px: float = 0.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``debias_marker_corners``' measurement from its stations (``_marker_stations``): grey values ``prof`` (M, P)
    and image points ``xy`` (M, P, 2) of which the first Smax x len(_T_PROFILE) are the border sites' profiles
    (``valid`` (M, Smax) the real ones): the shift applied per marker (M,) (the others' mean where a marker has
    too few sites), the measured one (NaN there) and its variance."""
    M, Smax = valid.shape
    T = len(_T_PROFILE)
    prof = prof[:, :Smax * T].reshape(M * Smax, T)
    step_xy = xy[:, 1:Smax * T:T] - xy[:, 0:Smax * T:T]  # each site's first two stations (M, Smax, 2)
    white, black = (prof[:, :10] @ _LEVEL_WEIGHTS).T
    mid = (white + black) / 2
    i_out = np.maximum((prof[:, 10:27] < mid[:, None]).argmax(axis=1), 1)  # white -> black
    i_in = np.maximum((prof[:, 27:] >= mid[:, None]).argmax(axis=1), 1)  # black -> white
    flat, at = prof.ravel(), _row_starts(len(prof), T)
    o0, o1 = flat[at + (9 + i_out)], flat[at + (10 + i_out)]
    n0, n1 = flat[at + (26 + i_in)], flat[at + (27 + i_in)]
    ok = (white - black >= 20) & (o0 >= mid) & (o1 < mid) & (n0 < mid) & (n1 >= mid)
    step = _EDGE[1] - _EDGE[0]
    # border thickness t_in - t_out (cells), each crossing interpolated between its two samples
    thickness = 1 + (i_in - i_out + (mid - n0) / np.maximum(n1 - n0, 1e-6) - (o0 - mid) / np.maximum(o0 - o1, 1e-6)) * step
    cell_px = np.hypot(step_xy[..., 0], step_xy[..., 1]).ravel() / (_T_PROFILE[1] - _T_PROFILE[0])
    delta_site = (-0.6 * (thickness - 1.0) * cell_px).reshape(M, Smax)
    ok = ok.reshape(M, Smax) & valid & (np.abs(delta_site) <= max_delta_px)  # far off: occluded, clipped, blurred
    w = ok.astype(np.float64)
    count = w.sum(axis=1)
    delta = (w * delta_site).sum(axis=1) / np.maximum(count, 1)
    enough = count >= min_sites
    some = enough.any()
    shift = np.where(enough, delta, float(delta[enough].mean()) if some else 0.0)
    var = (w * (delta_site - shift[:, None]) ** 2).sum(axis=1) / np.maximum(count - 1, 1) / np.maximum(count, 1)
    var = np.where(enough, var, float(var[enough].mean()) if some else 0.0)
    return shift, np.where(enough, delta, np.nan), var


#: (10, 2): a border site's white level (mean of its first 6 stations) and black level (the next 4)
_LEVEL_WEIGHTS = np.zeros((10, 2))
_LEVEL_WEIGHTS[:6, 0], _LEVEL_WEIGHTS[6:, 1] = 1 / 6, 1 / 4


def _shift_moves(z: np.ndarray, shift: np.ndarray, *, front: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """How the corners z (M, 4) complex move (M, 4) when each marker's edges move out by ``shift`` (M,) px, and
    their move per px of shift (M, 8) (x0 y0 x1 y1 ...).  Corner k (edges k - 1 and k, outward unit normals
    a, b) moves by shift (a + b) / (1 + a.b).  ``front``: the corners are known to run as a marker's own
    seen from its front (outward is then to the left of each edge in image coordinates)."""
    e = z[:, _NEXT] - z
    nrm = -1j * e / np.abs(e)
    if not front:
        nrm *= -np.sign(((z.mean(axis=1, keepdims=True) - z) * nrm.conjugate()).real)  # outward
    a, b = nrm[:, _PREV], nrm
    unit = (a + b) / (1 + (a * b.conjugate()).real)
    return shift[:, None] * unit, unit.view(np.float64).reshape(len(z), 8)


@functools.lru_cache(maxsize=4096)
def _marker_stations(bits: bytes, M: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``debias_marker_corners`` and ``fit_markers`` sample each of M markers (bits as bytes), in
    homogeneous unit-square coordinates UV1 (M, 3, P) (u, v, 1): per marker its border sites' profiles (``_marker_sites``; Smax sites x
    len(_T_PROFILE) stations, markers with fewer padded by repeating their first site), then its (n + 2)^2 cell
    centres (row-major, ``_cell_grid``); which site rows are real (M, Smax), and the inner cells' indices."""
    per = [_one_marker_stations(bits[k * n * n:(k + 1) * n * n], n) for k in range(M)]
    Smax = max(len(S) for S, _, _ in per)
    inner, uv = _cell_grid(n)
    T, cells = len(_T_PROFILE), len(uv)
    U, V = np.empty((M, Smax * T + cells)), np.empty((M, Smax * T + cells))
    valid = np.zeros((M, Smax), dtype=bool)
    for m, (S, u, v) in enumerate(per):
        k = len(S) * T
        valid[m, :len(S)] = True
        U[m, :k], V[m, :k] = u[:k], v[:k]
        fill_u, fill_v = (u[:T], v[:T]) if len(S) else (np.full(T, 0.5), np.full(T, 0.5))  # unused: not valid
        U[m, k:Smax * T], V[m, k:Smax * T] = np.tile(fill_u, Smax - len(S)), np.tile(fill_v, Smax - len(S))
        U[m, Smax * T:], V[m, Smax * T:] = u[k:], v[k:]
    return np.stack([U, V, np.ones_like(U)], axis=1), valid, inner


@functools.lru_cache(maxsize=1024)
def _one_marker_stations(bits: bytes, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One marker's sites (``_marker_sites``) and its stations u, v (unit square): the sites' profiles, then
    its cell centres."""
    S = _marker_sites(bits, n)
    _, uv = _cell_grid(n)
    side = n + 2.0
    u = np.concatenate([(S[:, 0, None] + S[:, 2, None] * _T_PROFILE).ravel(), uv[:, 0]]) / side
    v = np.concatenate([(S[:, 1, None] + S[:, 3, None] * _T_PROFILE).ravel(), uv[:, 1]]) / side
    return S, u, v


@functools.lru_cache(maxsize=1024)
def _marker_sites(bits: bytes, n: int) -> np.ndarray:
    """Sites (u, v, du, dv) in cells on one marker's inner border edge next to its white bits, (du, dv) inward
    across the border, three per bit (30, 50, 70 % along it, away from the bits' corners)."""
    side, sites = n + 2.0, []
    b = np.frombuffer(bits, dtype=np.uint8).reshape(n, n)
    for a in (0.3, 0.5, 0.7):
        sites += [(1 + j + a, 0.0, 0.0, 1.0) for j in np.flatnonzero(b[0])]
        sites += [(1 + j + a, side, 0.0, -1.0) for j in np.flatnonzero(b[n - 1])]
        sites += [(0.0, 1 + i + a, 1.0, 0.0) for i in np.flatnonzero(b[:, 0])]
        sites += [(side, 1 + i + a, -1.0, 0.0) for i in np.flatnonzero(b[:, n - 1])]
    return np.array(sites, dtype=np.float64).reshape(-1, 4)


def _crossings_along(img: np.ndarray, a: np.ndarray, d: np.ndarray, lengths: np.ndarray,
                     n_along: int, n_across: int = 17, *, dark_inside: bool = False,
                     offsets: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``_edge_crossings`` for edges a -> a + d (complex x + iy, (S,)) of one polarity-free kind (or, with
    ``dark_inside``, dark on the right of a -> a + d in image coordinates: a marker's outer edges in its own
    corner order), ``n_along`` points each over 12-88 % of the way and 0.08 x the length (2-5 px) across each
    side: points (S, n_along) complex (with ``offsets``: their offsets (S, n_along) px along the unit normal
    ``(-1j if dark_inside else 1j) d / |d|`` from the stations) and which are valid.  Row sums are matrix
    products (a third of the time of numpy's reductions on these small arrays)."""
    S = len(a)
    normal = (-1j if dark_inside else 1j) * d / np.maximum(lengths, 1e-9)  # d turned 90 degrees (outward)
    half = np.minimum(np.maximum(0.08 * lengths, 2.0), 5.0)
    base = a[:, None] + _along(n_along) * d[:, None]  # (S, T)
    if dark_inside:
        s, ok = edge_offsets(img, base, normal[:, None], half, n_across)
        return (s, ok) if offsets else (base + s * normal[:, None], ok)
    across = _ACROSS if n_across == 17 else np.linspace(-1.0, 1.0, n_across)
    xy = base[:, :, None] + ((half * normal)[:, None] * across)[:, None, :]
    prof = _remap_grey(img, xy.view(np.float64).reshape(1, -1, 2).astype(np.float32)).reshape(S * n_along, n_across)
    prof, flip, dark, bright = _dark_to_bright(prof, n_across)
    s, ok = _half_level(prof, dark, bright, across)
    s[flip] *= -1  # back to the unflipped side
    s = s.reshape(S, n_along) * half[:, None]
    if offsets:
        return s, ok.reshape(S, n_along)
    pts = base + s * normal[:, None]
    return pts, ok.reshape(S, n_along)


def edge_offsets(img: np.ndarray, base: np.ndarray, normal: np.ndarray, half: np.ndarray,
                 n_across: int = 17) -> tuple[np.ndarray, np.ndarray]:
    """Where a dark-inside edge crosses the half level between its dark and bright sides, as offsets (S, T) px
    along each station's unit ``normal`` (complex, (S, T) or (S, 1), pointing to the bright side) from the
    stations ``base`` (S, T) complex x + iy, each sampled at ``n_across`` points over +-``half`` (S,) px; and
    which are valid (contrast >= 20 grey levels and a first crossing of the half level found; a second crossing,
    e.g. a speck beyond the edge, is not looked for).  ``img`` grey or BGR (``_remap_grey``).
    One image sampling for all stations (the cost of a tracker's frame is its number of numpy calls)."""
    S, T = base.shape
    across = _ACROSS if n_across == 17 else np.linspace(-1.0, 1.0, n_across)
    xy = base[:, :, None] + (half[:, None] * normal)[:, :, None] * across
    prof = _remap_grey(img, xy.view(np.float64).reshape(1, -1, 2).astype(np.float32)).reshape(S * T, n_across)
    dark, bright = (prof @ _end_weights(n_across)).T
    s, ok = _half_level(prof, dark, bright, across)
    return s.reshape(S, T) * half[:, None], ok.reshape(S, T)


def _half_level(prof: np.ndarray, dark: np.ndarray, bright: np.ndarray,
                across: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each dark-to-bright profile (rows of ``prof``, sampled at ``across``) first reaches the level
    halfway between its ``dark`` and ``bright`` ends, interpolated between its two samples (in ``across``
    units), and whether it is a crossing (contrast >= 20 grey levels, the samples on either side of it)."""
    mid = (dark + bright) / 2
    j = np.maximum((prof >= mid[:, None]).argmax(axis=1), 1)  # the first sample at or above mid
    at = _row_starts(len(prof), prof.shape[1]) + j
    flat = prof.ravel()
    before, after = flat[at - 1], flat[at]
    ok = (bright - dark >= 20) & (after >= mid) & (before < mid)
    frac = (mid - before) / np.maximum(after - before, 1e-6)
    return across[0] + (j - 1 + frac) * (across[1] - across[0]), ok


def _fit_offsets(v: np.ndarray, ok: np.ndarray, a: np.ndarray, d: np.ndarray, lengths: np.ndarray,
                 normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
    """``_fit_rows`` for crossings measured as offsets ``v`` (S, T) px along each edge's unit ``normal`` from
    stations at ``_along(T)`` of a -> a + d (complex): the least-squares line v = v0 + b t in the edge's own
    frame, refitted once without points more than max(0.5 px, 4 RMS) off.  The stations' positions along the
    edge are exact, so the errors are all in v: ordinary least squares on six weighted sums (three matrix
    products) is the right fit and needs a third of the array operations of a total-least-squares fit in the
    image (the same line to (its slope)^2, ~1e-4 here).  Centre, unit direction and statistics as ``_fit_rows``."""
    T = v.shape[1]
    basis = _along_basis(T)  # (T, 3): 1, t, t^2
    tt = basis[:, 1]
    keep = ok.astype(np.float64)
    total = keep.sum()
    for k in range(2):
        if k and keep.sum() == total:
            break  # no point dropped: the refit is the fit
        w = keep
        S0, St, Stt = (w @ basis).T
        wv = w * v
        Sv, Stv = (wv @ basis[:, :2]).T
        n = np.maximum(S0, 1.0)
        tb, vb = St / n, Sv / n
        Stt_c = np.maximum(Stt - St * tb, 1e-12)
        b = (Stv - St * vb) / Stt_c  # px of offset per unit of t
        ssr = np.maximum((wv * v) @ basis[:, 0] - Sv * vb - b * (Stv - St * vb), 0.0)
        if k == 0:
            off = v - (vb[:, None] + b[:, None] * (tt - tb[:, None]))
            keep = (ok & (np.abs(off) <= np.maximum(0.5, 4 * np.sqrt(ssr / n))[:, None])).astype(np.float64)
    unit = d / lengths
    centre = a + tb * d + vb * normal
    direction = unit + (b / lengths) * normal
    direction /= np.abs(direction)
    return centre, direction, (ssr / np.maximum(n - 2, 1.0), n, Stt_c * lengths ** 2)


@functools.lru_cache(maxsize=64)
def _along_basis(T: int) -> np.ndarray:
    t = _along(T)
    return np.column_stack([np.ones(T), t, t * t])


@functools.lru_cache(maxsize=8)
def _end_weights(n_across: int) -> np.ndarray:
    """(n_across, 2): a profile's mean over its first and over its last fifth (at least 2 samples)."""
    q = max(2, n_across // 5)
    W = np.zeros((n_across, 2))
    W[:q, 0], W[-q:, 1] = 1 / q, 1 / q
    return W


@functools.lru_cache(maxsize=64)
def _row_starts(rows: int, width: int) -> np.ndarray:
    return np.arange(rows) * width


def _fit_rows(P: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
    """A total-least-squares line through each row's valid points (P (S, T) complex x + iy, ok (S, T)): centre
    and unit direction (complex), refitted once without points more than max(0.5 px, 4 RMS) off the first fit.
    The direction is half the angle of the second moment sum w (p - c)^2 = (sxx - syy) + 2i sxy.  Also the
    final fit's statistics (each (S,)): residual variance (2 dof taken), points used, sum of their squared
    positions along the line."""
    keep = ok.astype(np.float64)
    ones, ones_c = _ones(P.shape[1])
    total = keep.sum()
    for k in range(2):
        if k and keep.sum() == total:
            break  # no point dropped (the second pass keeps a subset of the valid points): the refit is the fit
        w = keep
        n = np.maximum(w @ ones, 1.0)
        centre = ((w * P) @ ones_c) / n
        r = P - centre[:, None]
        m2 = ((w * r) * r) @ ones_c  # (sxx - syy) + 2i sxy
        direction = np.exp(0.5j * np.angle(m2))
        rot = r * direction.conjugate()[:, None]  # along (real) and off (imaginary) the line
        off = rot.imag
        sum_off2 = (w * off * off) @ ones
        keep = (ok & (np.abs(off) <= np.maximum(0.5, 4 * np.sqrt(sum_off2 / n))[:, None])).astype(np.float64)
    along = rot.real
    return centre, direction, (sum_off2 / np.maximum(n - 2, 1.0), n, (w * along * along) @ ones)


@functools.lru_cache(maxsize=64)
def _ones(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,) real and complex ones: row sums of (S, n) arrays as matrix products (numpy's reductions cost ~3x
    on arrays this small)."""
    return np.ones(n), np.ones(n, dtype=np.complex128)


def marker_pose(marker_id: int, corners: np.ndarray, length: float, K: np.ndarray,
                dist: np.ndarray) -> MarkerPose | None:
    """``T_camera_marker`` by IPPE_SQUARE with the ambiguity ratio; None when there is no solution in front."""
    try:
        both = solve_pnp_both(marker_object_points(length), corners.reshape(4, 2), K, dist, method="ippe_square")
    except PnPError:
        return None
    best = both[0]
    alt = both[1] if len(both) > 1 else None
    ambiguity = float(best.rms_px / alt.rms_px) if alt is not None and alt.rms_px > 0 else 0.0
    return MarkerPose(int(marker_id), corners, best.T, best.rms_px, ambiguity, None if alt is None else alt.T)


def board_pose(name: str, board: cv2.aruco.Board, corners: list[np.ndarray], ids: np.ndarray, K: np.ndarray,
               dist: np.ndarray, gray: np.ndarray | None = None,
               charuco: cv2.aruco.CharucoDetector | None = None) -> BoardPose | None:
    """``T_camera_board`` from the detected markers (grid) or interpolated chessboard corners (ChArUco).

    None when fewer than MIN_BOARD_POINTS points of the board are seen.
    """
    mine = np.isin(ids, np.asarray(board.getIds()).reshape(-1))
    if not mine.any():
        return None
    sel_corners = [corners[i].reshape(1, 4, 2).astype(np.float32) for i in np.flatnonzero(mine)]
    sel_ids = ids[mine].reshape(-1, 1)
    if charuco is not None:
        cc, ci, _, _ = charuco.detectBoard(gray, markerCorners=sel_corners, markerIds=sel_ids)
        if ci is None or len(ci) < MIN_BOARD_POINTS:
            return None
        obj, img = board.matchImagePoints(cc, ci)
    else:
        obj, img = board.matchImagePoints(sel_corners, sel_ids)
    if obj is None or len(obj) < MIN_BOARD_POINTS:
        return None
    obj = obj.reshape(-1, 3).astype(np.float64)
    img = img.reshape(-1, 2).astype(np.float64)
    try:
        pose = solve_pnp(obj, img, K, dist, method="ippe")
    except PnPError:
        return None
    return BoardPose(name, pose.T, obj, img, pose.rms_px, ids[mine].copy())


def side_lengths_on_plane(corners: np.ndarray, T_camera_plane: np.ndarray, K: np.ndarray,
                          dist: np.ndarray) -> np.ndarray:
    """The 4 side lengths (m) of a quad's image ``corners`` back-projected onto the plane z = 0 of ``T_camera_plane``.

    Used to measure a marker's printed size against a board whose pose is known from its own geometry.
    """
    rays = cv2.undistortPoints(corners.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    d = np.column_stack([rays, np.ones(len(rays))])  # ray directions in the camera frame
    n = T_camera_plane[:3, 2]
    p0 = T_camera_plane[:3, 3]
    s = (n @ p0) / (d @ n)
    pts = d * s[:, None]
    return np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)


def draw(image: np.ndarray, corners: list[np.ndarray], ids: np.ndarray, K: np.ndarray, dist: np.ndarray,
         axes: list[tuple[np.ndarray, float]], rejected: list | None = None) -> np.ndarray:
    """A copy of ``image`` with the markers outlined and numbered, rejected candidates in red, and axes
    (``T_camera_x``, length m) drawn with cv2.drawFrameAxes."""
    out = image.copy()
    if rejected:
        cv2.aruco.drawDetectedMarkers(out, rejected, borderColor=(0, 0, 255))
    if len(ids):
        cv2.aruco.drawDetectedMarkers(out, [c.reshape(1, 4, 2).astype(np.float32) for c in corners],
                                      ids.reshape(-1, 1))
    for T, length in axes:
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        cv2.drawFrameAxes(out, K, dist, rvec, T[:3, 3].reshape(3, 1), length, 2)
    return out


@dataclass(frozen=True)
class Detections:
    """Everything found in one image: raw markers (corners, ids, rejected) and the solved poses."""

    corners: list
    ids: np.ndarray
    rejected: list
    markers: list  # MarkerPose of the single markers
    boards: list  # BoardPose of the boards seen
    refined: frozenset = frozenset()  # indices into ``corners`` already re-fitted on the marker's edges

    def poses(self) -> list[tuple[str, np.ndarray]]:
        """``(frame name, T_camera_frame)`` for every solved pose: ``marker_<id>``, ``board_<name>``."""
        return [(f"marker_{p.id}", p.T) for p in self.markers] + [(f"board_{b.name}", b.T) for b in self.boards]


class FrameDetector:
    """Single markers and boards in one image, with their poses.

    Single markers are the detected ids in ``ids`` (when given) or every id that belongs to no board.
    """

    def __init__(self, dictionary: cv2.aruco.Dictionary, marker_length: float, specs: tuple = (), *,
                 refine: str = "edges", ids: tuple[int, ...] = ()) -> None:
        self.marker_length = marker_length
        self.edges = refine == "edges"
        self.detector = make_detector(dictionary, refine)
        self.boards = [(spec.name, spec.make(dictionary)) for spec in specs]
        self.charuco = {spec.name: cv2.aruco.CharucoDetector(board)
                        for spec, (_, board) in zip(specs, self.boards) if spec.kind == "charuco"}
        self.board_ids = set(int(i) for spec in specs for i in spec.ids)
        # ChArUco poses come from the chessboard corners, so only these markers' own corners matter.
        self.grid_ids = set(int(i) for spec in specs if spec.kind == "grid" for i in spec.ids)
        self.ids = set(ids)

    def __call__(self, image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> Detections:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        corners, ids, rejected = detect(self.detector, gray)
        singles = [i for i, mid in enumerate(ids) if (mid in self.ids if self.ids else mid not in self.board_ids)]
        refined: set[int] = set()
        if self.edges:
            refined = set(singles) | {i for i, mid in enumerate(ids) if mid in self.grid_ids}
            for i in refined:
                corners[i] = refine_corners_on_edges(gray, corners[i], K, dist)
        markers = [p for i in singles if (p := marker_pose(ids[i], corners[i], self.marker_length, K, dist))]
        boards = [p for name, board in self.boards
                  if (p := board_pose(name, board, corners, ids, K, dist, gray, self.charuco.get(name)))]
        return Detections(corners, ids, rejected, markers, boards, frozenset(refined))


# ------------------------------------------------------------------------------------------ any one board

@dataclass(frozen=True)
class BoardObservation:
    """The points of one board found in one image: ``object_points`` (N, 3, board frame, m), ``image_points``
    (N, 2, px), ``ids`` (N,) indices into ``spec.object_points()``, and the ArUco markers seen (when the board
    has any).  ``found`` is False when nothing of the board was seen (N = 0)."""

    object_points: np.ndarray
    image_points: np.ndarray
    ids: np.ndarray
    marker_corners: tuple = ()
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))

    @property
    def found(self) -> bool:
        return len(self.ids) > 0

    def __len__(self) -> int:
        return len(self.ids)


def detect_board(gray: np.ndarray, spec: BoardSpec, calibration: Any = None, *, refine: str = "edges",
                 dictionary: cv2.aruco.Dictionary | str | None = None, fast: bool = False) -> BoardObservation:
    """The points of ``spec`` in a grey (or BGR) image; an observation with 0 points when it is not there.

    Chessboards: ``findChessboardCorners`` + ``cornerSubPix``, falling back to ``findChessboardCornersSB``
    (slow: ~50x at 1280x720) unless ``fast`` (a live preview; ``fast`` also quick-rejects an image without a
    board, ``CALIB_CB_FAST_CHECK``);
    ChArUco: ``CharucoDetector`` (given the calibration, it interpolates corners through the lens model);
    circle grids: ``findCirclesGrid`` (asymmetric); grids and single markers: ``ArucoDetector`` and
    ``matchImagePoints``.  ``refine = "edges"`` (the default) then re-fits every chessboard / ChArUco corner
    on the square edges through it (``refine_saddles_on_edges``: ~0.015 px on exact renders against OpenCV's
    ~0.07) and every marker corner on the marker's edges (``refine_corners_on_edges``); ``"none"`` keeps
    OpenCV's corners (the markers' own ``subpix`` / ``contour`` refinements are ``make_detector``'s).
    ``calibration`` is a ``CameraCalibration`` (or None: distorted lines are then fitted as they are, over
    two squares only).
    """
    gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY) if gray.ndim == 3 else gray
    if spec.kind == "chessboard":
        return _chessboard(gray, spec, refine, fast)
    if spec.kind == "circles":
        return _circles(gray, spec)
    K, dist = _intrinsics(calibration)
    board = spec.cv_board(dictionary)
    if spec.kind == "charuco":
        return _charuco(gray, spec, board, K, dist, refine)
    detector = make_detector(spec.cv_dictionary(dictionary), refine)
    corners, ids, _ = detect(detector, gray, edges=refine == "edges", K=K, dist=dist)
    mine = np.isin(ids, spec.ids)
    corners = tuple(c for c, m in zip(corners, mine) if m)
    ids = ids[mine]
    if not len(ids):
        return _nothing()
    order = np.argsort(ids, kind="stable")
    if len(np.unique(ids)) != len(ids):  # the same id twice: a mirror or a second print; keep neither
        keep = [i for i in order if np.sum(ids == ids[i]) == 1]
        order = np.asarray(keep, dtype=np.intp)
        if not len(order):
            return _nothing()
    corners, ids = tuple(corners[i] for i in order), ids[order]
    pids = ((ids - spec.first_id)[:, None] * 4 + np.arange(4)[None, :]).reshape(-1)
    img = np.concatenate(corners).reshape(-1, 2)
    return BoardObservation(spec.object_points()[pids], img, pids.astype(np.int32), corners, ids)


def _nothing(marker_corners: tuple = (), marker_ids: np.ndarray | None = None) -> BoardObservation:
    return BoardObservation(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, dtype=np.int32), marker_corners,
                            np.zeros(0, dtype=np.int32) if marker_ids is None else marker_ids)


def _intrinsics(calibration: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """K and dist of a pinhole calibration; (None, None) without one or for a fisheye lens (OpenCV's
    ArUco code knows only the pinhole model)."""
    if calibration is None or getattr(calibration, "model", "") == "fisheye":
        return None, None
    return np.asarray(calibration.K, dtype=np.float64), np.asarray(calibration.dist, dtype=np.float64)


#: The largest bend of a grid line a real chessboard view shows: the second difference of three neighbouring
#: corners over their spacing (perspective and lens: at most 0.19 measured at a 72 deg tilt).  A corner off the grid
#: bends it more: a board cut by the image border that findChessboardCornersSB still returned with one corner on
#: the border (0.54), two corners merged by too large a cornerSubPix window (~1).
MAX_GRID_BEND = 0.35
#: OpenCV's calibration sample's cornerSubPix criteria (30 iterations or 0.001 px), as the reference pipeline has.
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.001)


def _chessboard(gray: np.ndarray, spec: BoardSpec, refine: str = "edges", fast: bool = False) -> BoardObservation:
    """OpenCV's classic detector + ``cornerSubPix`` first (~13 ms at 1280x720 here), the sector-based
    ``findChessboardCornersSB`` (50x slower, finds more boards in hard images) only when it fails and not
    ``fast``; then the corners in the board's order and, with ``refine = "edges"``, re-fitted on the edges."""
    size = (spec.cols, spec.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_FAST_CHECK if fast else 0)
    ok, corners = cv2.findChessboardCorners(gray, size, flags=flags)
    if ok:
        corners = cv2.cornerSubPix(gray, corners.astype(np.float32), _subpix_window(corners.reshape(-1, 2), size),
                                   (-1, -1), _SUBPIX_CRITERIA)
    elif not fast:
        ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE |
                                                  cv2.CALIB_CB_EXHAUSTIVE)
        ok = ok and _squares_alternate(gray, corners.reshape(-1, 2).astype(np.float64), size)
    if not ok or not _grid_is_regular(corners.reshape(-1, 2).astype(np.float64), size):
        return _nothing()
    img = _black_square_first(gray, corners.reshape(-1, 2).astype(np.float64), size)
    ids = np.arange(len(img), dtype=np.int32)
    if refine == "edges":
        img = refine_saddles_on_edges(gray, img, ids, spec)
    return BoardObservation(spec.object_points(), img, ids)


def _grid_is_regular(corners: np.ndarray, size: tuple[int, int]) -> bool:
    """Whether no grid line bends more than MAX_GRID_BEND at any corner (a view with a misplaced corner would
    give a wrong correspondence; such a view is dropped whole, as OpenCV cannot say which corner is wrong)."""
    grid = corners.reshape(size[1], size[0], 2)
    for lines in (grid, grid.transpose(1, 0, 2)):
        if lines.shape[1] < 3:
            continue
        bend = lines[:, :-2] - 2 * lines[:, 1:-1] + lines[:, 2:]
        span = lines[:, 2:] - lines[:, :-2]
        if ((bend * bend).sum(axis=2) > (MAX_GRID_BEND / 2) ** 2 * (span * span).sum(axis=2)).any():
            return False
    return True


def _squares_alternate(gray: np.ndarray, corners: np.ndarray, size: tuple[int, int], margin: float = 10.0) -> bool:
    """Whether the (cols + 1) x (rows + 1) squares around the corners, the outer ring extrapolated, alternate dark
    and bright wherever two neighbours are both in the image (each darker than its bright neighbours by ``margin``
    grey levels).  ``findChessboardCornersSB`` returned boards partly out of view as a grid shifted by one row, its
    last "corners" on the board's edge against the white margin: the squares beyond them are all white.  (The
    classic detector builds its corners from pairs of dark quads, so only SB's result needs this.)"""
    g = corners.reshape(size[1], size[0], 2)
    g = np.concatenate([2 * g[:, :1] - g[:, 1:2], g, 2 * g[:, -1:] - g[:, -2:-1]], axis=1)
    g = np.concatenate([2 * g[:1] - g[1:2], g, 2 * g[-1:] - g[-2:-1]], axis=0)
    centres = (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:]) / 4
    x, y = np.rint(centres[..., 0]).astype(int), np.rint(centres[..., 1]).astype(int)
    inside = (x >= 1) & (x < gray.shape[1] - 1) & (y >= 1) & (y < gray.shape[0] - 1)
    grey = np.full(x.shape, np.nan)
    blurred = cv2.blur(gray, (3, 3))
    grey[inside] = blurred[y[inside], x[inside]]
    parity = (np.add.outer(np.arange(x.shape[0]), np.arange(x.shape[1])) % 2).astype(bool)
    dark = parity if np.nanmean(grey[parity]) < np.nanmean(grey[~parity]) else ~parity
    sign = np.where(dark, 1.0, -1.0)  # + where the square should be the darker one of a pair
    for a, b, s in ((grey[:, :-1], grey[:, 1:], sign[:, :-1]), (grey[:-1], grey[1:], sign[:-1])):
        both = ~(np.isnan(a) | np.isnan(b))
        if np.any(s[both] * (b[both] - a[both]) < margin):
            return False
    return True


def _black_square_first(gray: np.ndarray, corners: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Corners in the board's order: corner 0 next to the black outer corner square (as ``render`` draws it).

    OpenCV returns a chessboard's corners from either end (the two detectors even disagree); when the
    corner squares at the two ends differ in colour (cols + rows odd) that tells which end is which, and
    the order is reversed when needed.  Each corner square is read on its diagonal neighbour inside the grid
    (the square between the first two corners of the first two rows: a checkerboard's diagonal neighbours share
    their colour), which lies in the image whenever the corners do; the corner square itself may not (a board
    at the image border).  A board that looks the same turned by 180 degrees keeps OpenCV's order.
    """
    c, cols = corners.reshape(-1, 2), size[0]
    first = _grey_at(gray, (c[0] + c[1] + c[cols] + c[cols + 1]) / 4)
    last = _grey_at(gray, (c[-1] + c[-2] + c[-1 - cols] + c[-2 - cols]) / 4)
    if (size[0] + size[1]) % 2 == 1 and first > last + 30:  # 30 grey levels: clearly white vs black
        return corners[::-1].copy()
    return corners


def _grey_at(gray: np.ndarray, p: np.ndarray) -> float:
    """Mean grey of the 3 x 3 pixels around ``p``; NaN outside the image."""
    x, y = int(round(float(p[0]))), int(round(float(p[1])))
    if not (0 <= x < gray.shape[1] and 0 <= y < gray.shape[0]):
        return float("nan")
    patch = gray[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]
    return int(patch.sum()) / patch.size


def _subpix_window(corners: np.ndarray, size: tuple[int, int]) -> tuple[int, int]:
    """cornerSubPix's half window: under half the smallest corner spacing (a larger one pulls in the
    neighbouring corner: OpenCV's sample's fixed 11 collapses corners of a board tilted ~70 deg), at most
    that 11 (a 23 x 23 window) where the squares are large, which averages the most noise."""
    grid = corners.reshape(size[1], size[0], 2)
    along, down = grid[:, 1:] - grid[:, :-1], grid[1:] - grid[:-1]
    spacing = float(np.sqrt(min((along * along).sum(axis=2).min(initial=np.inf),
                                (down * down).sum(axis=2).min(initial=np.inf))))
    half = int(min(max(spacing * 0.4, 2.0), 11.0))
    return half, half


def _charuco(gray: np.ndarray, spec: BoardSpec, board: cv2.aruco.CharucoBoard, K: np.ndarray | None,
             dist: np.ndarray | None, refine: str) -> BoardObservation:
    params = cv2.aruco.CharucoParameters()
    if K is not None:
        params.cameraMatrix, params.distCoeffs = K, dist
    detector = cv2.aruco.CharucoDetector(board, params)
    cc, ci, mc, mi = detector.detectBoard(gray)
    markers = tuple(c.reshape(4, 2).astype(np.float64) for c in (mc or ()))
    marker_ids = np.zeros(0, dtype=np.int32) if mi is None else mi.reshape(-1).astype(np.int32)
    if ci is None or not len(ci):
        return _nothing(markers, marker_ids)
    ids = ci.reshape(-1).astype(np.int32)
    img = cc.reshape(-1, 2).astype(np.float64)
    if refine == "edges":
        img = refine_saddles_on_edges(gray, img, ids, spec, K, dist)
    return BoardObservation(spec.object_points()[ids], img, ids, markers, marker_ids)


def refine_saddles_on_edges(gray: np.ndarray, corners: np.ndarray, ids: np.ndarray, spec: BoardSpec,
                            K: np.ndarray | None = None, dist: np.ndarray | None = None) -> np.ndarray:
    """Chessboard / ChArUco inner corners as the intersection of the two grid lines through each, each line
    fitted to sub-pixel points on the square edges on both sides of the corner.

    Written here because OpenCV's saddle-point refinement (``cornerSubPix``, which the ChArUco detector
    uses; ``findChessboardCornersSB``'s own) lands ~0.05-0.1 px off on an exactly rendered board, while an
    edge's half-level crossing is unbiased for an area-sampled step and the two lines pass through the
    corner.  Edges are sampled only inside the white border around a ChArUco marker, over one square each
    side of the corner (two on the one side a rim corner has) so that a distorted line is nearly straight;
    ``K``/``dist`` straighten it first when given.  A corner lacking a line, or whose fit moves it more
    than 1.5 px, is kept as it was.  Vectorised over all corners (one ``cv2.remap`` for every sample).
    """
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    n = len(corners)
    cols = spec.cols - 1 if spec.kind == "charuco" else spec.cols
    at = {int(i): k for k, i in enumerate(ids)}
    seg_a, seg_b, group = [], [], []
    for k, pid in enumerate(ids):
        for d, step in enumerate((1, cols)):  # along the row, along the column
            for i, j in _segments(at, int(pid), step, cols):
                seg_a.append(i)
                seg_b.append(j)
                group.append(2 * k + d)
    if not seg_a:
        return corners.copy()
    seg_a, seg_b, group = np.array(seg_a), np.array(seg_b), np.array(group)
    lengths = np.linalg.norm(corners[seg_b] - corners[seg_a], axis=1)
    shortest = np.full(n, np.inf)
    np.minimum.at(shortest, group // 2, lengths)
    margin = 0.5 * (spec.square_length - spec.marker_length) / spec.square_length if spec.kind == "charuco" else 0.5
    half = np.minimum(0.6 * margin * shortest[group // 2], 4.0)  # across an edge, inside the white border
    pts, ok = _edge_crossings(gray.astype(np.float32), corners[seg_a], corners[seg_b], half)
    ok &= ((lengths >= 8) & (half >= 1.0))[:, None]
    P = pts[ok]
    g = np.repeat(group, ok.shape[1])[ok.ravel()]
    undistort = K is not None and dist is not None and np.any(np.asarray(dist) != 0)
    if undistort and len(P):
        P = cv2.undistortPoints(P.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    centre, direction, count = _fit_lines(P, g, 2 * n)
    p, u, q, v = centre[0::2], direction[0::2], centre[1::2], direction[1::2]
    det = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    usable = (count[0::2] >= 6) & (count[1::2] >= 6) & (np.abs(det) >= 0.2)  # not nearly parallel (grazing)
    w = q - p
    x = p + ((w[:, 0] * v[:, 1] - w[:, 1] * v[:, 0]) / np.where(usable, det, 1.0))[:, None] * u
    if undistort and usable.any():
        normalised = cv2.undistortPoints(x.reshape(-1, 1, 2), K, None).reshape(-1, 2)
        x = cv2.projectPoints(np.column_stack([normalised, np.ones(n)]), np.zeros(3), np.zeros(3), K, dist)[0] \
            .reshape(-1, 2)
    usable &= np.linalg.norm(x - corners, axis=1) <= 1.5
    return np.where(usable[:, None], x, corners)


def _segments(at: dict, pid: int, step: int, cols: int) -> list[tuple[int, int]]:
    """Index pairs of detected, consecutive corners on ``pid``'s grid line: one edge either side, or two
    on the one side a corner at the board's rim has (a short span keeps a distorted line nearly straight)."""
    r, c = divmod(pid, cols)
    sides = []
    for sign in (-1, 1):
        chain, here = [], pid
        for _ in range(2):
            nxt = here + sign * step
            if nxt not in at or (nxt // cols != r if step == 1 else nxt % cols != c):
                break
            chain.append((at[here], at[nxt]))
            here = nxt
        sides.append(chain)
    if sides[0] and sides[1]:
        return [sides[0][0], sides[1][0]]
    return sides[0] + sides[1]


def _dark_to_bright(prof: np.ndarray, n_across: int) -> tuple[np.ndarray, ...]:
    """Edge profiles (one per row) turned to run dark -> bright: (profiles, which were flipped, dark and bright
    levels from each end's fifth)."""
    left, right = (prof @ _end_weights(n_across)).T
    flip = left > right
    prof = np.where(flip[:, None], prof[:, ::-1], prof)
    return prof, flip, np.minimum(left, right), np.maximum(left, right)


def _edge_crossings(img: np.ndarray, a: np.ndarray, b: np.ndarray, half: np.ndarray,
                    along: tuple[float, float] = (0.2, 0.8), n_along: int = 16,
                    n_across: int = 17) -> tuple[np.ndarray, np.ndarray]:
    """Where each edge a[i] -> b[i] crosses half-level: points (S, n_along, 2) and which are valid.

    Each point is where the intensity profile across the edge crosses halfway between its dark and its
    bright side, which an area-sampled step edge puts on the edge itself.  Samples run over the ``along``
    fraction of the way (away from the corners) and ``half[i]`` px across each side.  Either side may be
    the dark one (a chessboard's polarity flips at every corner); an edge needs 20 grey levels of contrast.
    """
    d = b - a
    length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    normal = np.column_stack([-d[:, 1], d[:, 0]]) / length[:, None]
    ts = np.linspace(along[0], along[1], n_along)
    across = np.linspace(-1.0, 1.0, n_across)  # symmetric, so reversing a profile mirrors the offsets
    offsets = half[:, None] * across[None, :]  # (S, O)
    base = a[:, None, :] + ts[None, :, None] * d[:, None, :]  # (S, T, 2)
    samples = base[:, :, None, :] + offsets[:, None, :, None] * normal[:, None, None, :]  # (S, T, O, 2)
    S = len(a)
    prof = cv2.remap(img, samples[..., 0].reshape(S * n_along, n_across).astype(np.float32),
                     samples[..., 1].reshape(S * n_along, n_across).astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    prof, flip, dark, bright = _dark_to_bright(prof, n_across)
    mid = (dark + bright) / 2
    above = prof >= mid[:, None]
    j = np.argmax(above, axis=1)
    ok = (bright - dark >= 20) & above.any(axis=1) & (j > 0)
    j = np.maximum(j, 1)
    rows = np.arange(len(prof))
    before, after = prof[rows, j - 1], prof[rows, j]
    frac = (mid - before) / np.maximum(after - before, 1e-6)
    s = (across[j - 1] + frac * (across[1] - across[0])) * np.repeat(half, n_along)
    s = np.where(flip, -s, s)  # back to the unflipped side
    pts = base.reshape(-1, 2) + s[:, None] * np.repeat(normal, n_along, axis=0)
    return pts.reshape(S, n_along, 2), ok.reshape(S, n_along)


def _fit_lines(P: np.ndarray, group: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total-least-squares lines through the points of each group (centre, unit direction, point count),
    refitted once without points more than max(0.5 px, 4 RMS) off the first fit (occlusion, a stray edge)."""
    keep = np.ones(len(P), dtype=bool)
    for _ in range(2):
        count = np.bincount(group[keep], minlength=n_groups).astype(np.float64)
        safe = np.maximum(count, 1.0)
        centre = np.column_stack([np.bincount(group[keep], P[keep, i], n_groups) for i in (0, 1)]) / safe[:, None]
        r = P - centre[group]
        sxx, syy, sxy = (np.bincount(group[keep], w, n_groups) for w in
                         (r[keep, 0] ** 2, r[keep, 1] ** 2, r[keep, 0] * r[keep, 1]))
        angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)
        direction = np.column_stack([np.cos(angle), np.sin(angle)])
        off = r[:, 0] * -direction[group, 1] + r[:, 1] * direction[group, 0]
        rms = np.sqrt(np.bincount(group[keep], off[keep] ** 2, n_groups) / safe)
        keep = np.abs(off) <= np.maximum(0.5, 4 * rms[group])
    return centre, direction, count


def _circles(gray: np.ndarray, spec: BoardSpec) -> BoardObservation:
    params = cv2.SimpleBlobDetector_Params()
    params.minArea, params.maxArea = 10.0, float(gray.shape[0] * gray.shape[1]) / 4  # the default caps at 5000 px
    ok, centres = cv2.findCirclesGrid(gray, (spec.cols, spec.rows), flags=cv2.CALIB_CB_ASYMMETRIC_GRID,
                                      blobDetector=cv2.SimpleBlobDetector_create(params))
    if not ok:
        return _nothing()
    img = centres.reshape(-1, 2).astype(np.float64)
    return BoardObservation(spec.object_points(), img, np.arange(len(img), dtype=np.int32))
