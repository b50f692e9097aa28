"""ArUco marker and board detection and pose estimation (OpenCV 5), free of any plugin or device state.

Single markers are solved with SOLVEPNP_IPPE_SQUARE through ``solvePnPGeneric``, which returns both
solutions of the planar ambiguity with their reprojection errors: a marker seen nearly front-on at a
distance has two poses that explain the image almost equally well (the ratio of the errors near 1).
Boards are solved from all their points (``matchImagePoints`` + ``solvePnP``), which removes that ambiguity.
``FrameDetector`` does all of it for one image; it is what the plugin calls per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.geometry import T_from_rvec_tvec

MIN_BOARD_POINTS = 6


@dataclass(frozen=True)
class MarkerPose:
    """One detected marker: its image corners (4x2, TL TR BR BL) and ``T_camera_marker``."""

    id: int
    corners: np.ndarray
    T: np.ndarray
    reprojection_px: float  # RMS over the 4 corners, best solution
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


def refine_corners_on_edges(gray: np.ndarray, corners: np.ndarray, K: np.ndarray | None = None,
                            dist: np.ndarray | None = None) -> np.ndarray:
    """A marker's 4 corners as the intersections of lines fitted to sub-pixel points on its 4 edges.

    Written here because OpenCV's refinements are biased on a marker's L-shaped corners (measured on
    exactly rendered images: ``cornerSubPix`` ~0.2 px inward, ``CORNER_REFINE_CONTOUR`` ~0.7 px), which
    costs about 1 degree at 0.3 m.  Each edge point is where the intensity profile across the edge crosses
    halfway between the black inside and the white outside, which an area-sampled step edge puts on the
    edge itself.  Returns the input corners when an edge has too little contrast to fit.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    x0, y0 = np.maximum(np.floor(c.min(axis=0)).astype(int) - 8, 0)
    x1, y1 = np.ceil(c.max(axis=0)).astype(int) + 9
    origin = np.array([x0, y0], dtype=np.float64)
    img = gray[y0:y1, x0:x1].astype(np.float32)  # only the marker's neighbourhood
    lines = []
    for k in range(4):
        pts = _edge_points(img, c[k] - origin, c[(k + 1) % 4] - origin, centre=c.mean(axis=0) - origin) + origin
        if len(pts) < 4:
            return c
        if K is not None and dist is not None and np.any(np.asarray(dist) != 0):
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        vx, vy, x0, y0 = cv2.fitLine(pts.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        lines.append((np.array([x0, y0], dtype=np.float64), np.array([vx, vy], dtype=np.float64)))
    out = np.empty((4, 2))
    for k in range(4):  # corner k is where edge k-1 (into it) meets edge k (out of it)
        (p, u), (q, v) = lines[k - 1], lines[k]
        A = np.column_stack([u, -v])
        if abs(np.linalg.det(A)) < 1e-6:
            return c
        s = np.linalg.solve(A, q - p)[0]
        out[k] = p + s * u
    if K is not None and dist is not None and np.any(np.asarray(dist) != 0):
        normalised = cv2.undistortPoints(out.reshape(-1, 1, 2), K, None).reshape(-1, 2)
        pts3 = np.column_stack([normalised, np.ones(4)])
        out = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    if np.max(np.linalg.norm(out - c, axis=1)) > 3.0:
        return c  # a fit that moved a corner this far went wrong (occlusion, blur): keep OpenCV's
    return out


def _edge_points(img: np.ndarray, a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Sub-pixel points on the edge a -> b (dark inside toward ``centre``, bright outside)."""
    d = b - a
    length = float(np.linalg.norm(d))
    if length < 8:
        return np.zeros((0, 2))
    d /= length
    n = np.array([-d[1], d[0]])
    if np.dot(centre - a, n) > 0:
        n = -n  # n points outward, to the white side
    half = float(np.clip(0.08 * length, 2.0, 5.0))
    offsets = np.arange(-half, half + 1e-9, 0.25, dtype=np.float64)
    ts = np.linspace(0.12, 0.88, int(np.clip(length / 2, 6, 60)))
    base = a[None, :] + ts[:, None] * (b - a)[None, :]
    samples = base[:, None, :] + offsets[None, :, None] * n[None, None, :]
    prof = cv2.remap(img, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    q = max(2, len(offsets) // 5)
    dark, bright = prof[:, :q].mean(axis=1), prof[:, -q:].mean(axis=1)
    mid = ((dark + bright) / 2)[:, None]
    above = prof >= mid
    j = np.argmax(above, axis=1)  # first sample on the bright side
    ok = (bright - dark >= 20) & above.any(axis=1) & (j > 0)
    rows = np.flatnonzero(ok)
    j = j[rows]
    before, after = prof[rows, j - 1], prof[rows, j]
    frac = (mid[rows, 0] - before) / np.maximum(after - before, 1e-6)
    s = offsets[j - 1] + frac * 0.25
    return base[rows] + s[:, None] * n[None, :]


def marker_pose(marker_id: int, corners: np.ndarray, length: float, K: np.ndarray,
                dist: np.ndarray) -> MarkerPose | None:
    """``T_camera_marker`` by IPPE_SQUARE with the ambiguity ratio; None when OpenCV finds no solution."""
    obj = marker_object_points(length)
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, corners.reshape(4, 1, 2), K, dist,
                                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        return None
    errors = np.asarray(errors, dtype=float).reshape(-1)
    order = np.argsort(errors)
    best = order[0]
    T = T_from_rvec_tvec(rvecs[best], tvecs[best])
    if T[2, 3] <= 0:
        return None  # behind the camera: not a physical solution
    alt = T_from_rvec_tvec(rvecs[order[1]], tvecs[order[1]]) if n > 1 else None
    ambiguity = float(errors[best] / errors[order[1]]) if n > 1 and errors[order[1]] > 0 else 0.0
    return MarkerPose(int(marker_id), corners, T, float(errors[best]), ambiguity, alt)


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
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = T_from_rvec_tvec(rvec, tvec)
    if T[2, 3] <= 0:
        return None
    return BoardPose(name, T, obj, img, rms, ids[mine].copy())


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
