"""Target feature model M (paper 001, III-B): reference-image descriptors with 3D points p_M.

Geometry convention (the renderer and the ground truth use the same one):
  the target is the reference image printed flat at physical width ``width_m``.  The target frame has
  its origin at the image's top-left *corner*, x along the image rows (to the right), y down the
  columns, z = x cross y pointing into the print (away from a camera that sees the picture upright),
  so the target plane is z = 0.  A keypoint at OpenCV pixel coordinates (u, v) (integers are pixel
  centres) lies at p_M = ((u + 0.5) s, (v + 0.5) s, 0) with s = width_m / image width in pixels.
  ArUco GridBoard uses the same axes (origin at the first marker's top-left corner, y down).

The model is multi-scale: features are detected on copies of the reference down-scaled to the sizes
at which the camera sees the target, so the structure a frame resolves is represented.  Near-duplicate descriptors of one point
result, which the pipeline's ratio test handles (second neighbour taken >= 3 mm away).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_bytes

from .features import canonical_detector, detect, make_detector

#: Fewest distinct model feature locations accepted.  PnP-RANSAC needs >= 6 correspondences for an over-determined,
#: checkable pose; in the frames we saw 10-40% of the model match, so fewer than 20 model features
#: leaves most views below that.
MIN_MODEL_FEATURES = 20
#: Widths (px) at which the camera sees the target: a 12 cm target at 0.35-0.6 m with fx ~ 615 px
#: spans ~120-210 px; the model is detected on copies of the reference this wide.
VIEW_WIDTHS_PX = (256.0, 180.0, 128.0)
#: Descriptors closer than this on the target count as one location for that minimum.
DISTINCT_RESOLUTION_M = 0.001
MODEL_FORMAT = "surgapp.glenoid.target_model"
MODEL_VERSION = 1


class TargetModelError(ConfigError):
    """The target image or model file cannot be used (missing, unreadable, too plain, wrong format)."""


@dataclass(frozen=True, eq=False)
class TargetModel:
    detector: str                 # "SIFT", "KAZE", "AKAZE" or "ORB"
    keypoints_px: np.ndarray      # (N, 2) float64, reference-image pixel coordinates
    points_m: np.ndarray          # (N, 3) float64, p_M in the target frame (metres, z = 0)
    descriptors: np.ndarray       # (N, D) float32 (SIFT, KAZE) or uint8 (AKAZE, ORB)
    image_size: tuple[int, int]   # reference image (width, height) in pixels
    width_m: float                # physical width of the printed target
    scales: tuple[float, ...] = (1.0,)
    source: str = ""              # where the reference image came from (for people)

    def __post_init__(self) -> None:
        n = len(self.points_m)
        if self.keypoints_px.shape != (n, 2) or self.points_m.shape != (n, 3) or len(self.descriptors) != n:
            raise TargetModelError("target model arrays disagree in length: keypoints "
                                   f"{self.keypoints_px.shape}, points {self.points_m.shape}, "
                                   f"descriptors {self.descriptors.shape}")
        for arr in (self.keypoints_px, self.points_m, self.descriptors):
            arr.setflags(write=False)

    @property
    def n_features(self) -> int:
        return len(self.points_m)

    @property
    def pixel_size_m(self) -> float:
        return self.width_m / self.image_size[0]

    @property
    def height_m(self) -> float:
        return self.image_size[1] * self.pixel_size_m

    def outline_m(self) -> np.ndarray:
        """(4, 3) corners of the printed target in the target frame: TL, TR, BR, BL."""
        w, h = self.width_m, self.height_m
        return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=float)

    def centre_m(self) -> np.ndarray:
        return np.array([self.width_m / 2, self.height_m / 2, 0.0])

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write a compressed .npz (arrays + a JSON metadata string), atomically, no pickle."""
        meta = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "detector": self.detector,
                "image_size": list(self.image_size), "width_m": self.width_m,
                "scales": list(self.scales), "source": self.source, "n_features": self.n_features}
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(json.dumps(meta)), keypoints_px=self.keypoints_px,
                            points_m=self.points_m, descriptors=self.descriptors)
        return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TargetModel":
        path = Path(path)
        if not path.is_file():
            raise TargetModelError(f"target model file {path} does not exist; build one with "
                                   "build_target_model(...).save(path)")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: np.array(data[k]) for k in ("keypoints_px", "points_m", "descriptors")}
        except (OSError, ValueError, KeyError) as exc:
            raise TargetModelError(f"{path} is not a target model file ({exc})") from None
        if meta.get("format") != MODEL_FORMAT or meta.get("version") != MODEL_VERSION:
            raise TargetModelError(f"{path} is not a version-{MODEL_VERSION} target model "
                                   f"(format {meta.get('format')!r}, version {meta.get('version')!r})")
        return cls(detector=meta["detector"], image_size=tuple(meta["image_size"]),
                   width_m=float(meta["width_m"]), scales=tuple(meta["scales"]),
                   source=meta.get("source", ""), **arrays)


def load_target_image(path: str | os.PathLike) -> np.ndarray:
    """Read a reference image as BGR uint8; a missing or unreadable file names the path."""
    path = Path(path)
    if not path.is_file():
        raise TargetModelError(f"target image {path} does not exist; give the path of a photo of the target")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise TargetModelError(f"target image {path} cannot be read as an image (PNG/JPEG/TIFF expected)")
    return image


def build_target_model(image_bgr: np.ndarray | str | os.PathLike, width_m: float, detector: str = "SIFT", *,
                       max_features: int = 3000, scales: tuple[float, ...] | None = None,
                       view_widths_px: tuple[float, ...] = VIEW_WIDTHS_PX,
                       min_features: int = MIN_MODEL_FEATURES) -> TargetModel:
    """Detect features on down-scaled copies of the reference image and map them to p_M.

    The copies are ``view_widths_px`` wide (never up-sampled): the sizes at which the camera sees the
    target, so the model holds the structure visible at working distance rather than fine detail
    no frame resolves (and matching stays fast).  ``scales`` (fractions of the reference width)
    overrides that.  ``max_features`` is shared between the scales in proportion to each scale's
    area (at least 1/8 of it each).  Fewer than ``min_features`` distinct feature locations raises
    :class:`TargetModelError`.
    """
    source = ""
    if not isinstance(image_bgr, np.ndarray):
        source = str(image_bgr)
        image_bgr = load_target_image(image_bgr)
    name = canonical_detector(detector)
    gray = _to_gray(image_bgr)
    if not (width_m > 0 and np.isfinite(width_m)):
        raise TargetModelError(f"target width must be a positive number of metres, got {width_m!r}")
    height_px, width_px = gray.shape
    if scales is None:
        scales = tuple(dict.fromkeys(min(1.0, round(w / width_px, 4)) for w in view_widths_px))
    budgets = _scale_budgets(scales, max_features)
    kps, descs = [], []
    for scale, budget in zip(scales, budgets):
        scaled = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        keypoints, descriptors = detect(make_detector(name, max_features=budget), scaled, budget)
        if descriptors is None:
            continue
        pts = np.array([kp.pt for kp in keypoints], dtype=float)
        # pixel centres of the scaled image map back through the image corners, not the origin
        kps.append((pts + 0.5) / scale - 0.5)
        descs.append(descriptors)
    keypoints_px = np.concatenate(kps) if kps else np.empty((0, 2))
    n = len(keypoints_px)
    s = width_m / width_px
    points_m = np.column_stack([(keypoints_px + 0.5) * s, np.zeros(n)])
    n_distinct = distinct_locations(points_m)
    if n_distinct < min_features:
        raise TargetModelError(
            f"the target image{' ' + source if source else ''} gave only {n_distinct} distinct {name} feature "
            f"locations ({n} descriptors), {min_features} are needed for pose estimation; use a more "
            "textured or larger image")
    return TargetModel(detector=name, keypoints_px=keypoints_px, points_m=points_m,
                       descriptors=np.ascontiguousarray(np.concatenate(descs)),
                       image_size=(width_px, height_px), width_m=float(width_m),
                       scales=tuple(float(x) for x in scales), source=source)


def distinct_locations(points_m: np.ndarray, resolution_m: float = DISTINCT_RESOLUTION_M) -> int:
    """Number of distinct feature locations: SIFT gives one blob several orientations and the
    multi-scale model repeats it, so descriptors overstate what PnP can use.  Points are binned on a
    ``resolution_m`` grid in the target plane."""
    if len(points_m) == 0:
        return 0
    return len(np.unique(np.floor(np.asarray(points_m)[:, :2] / resolution_m).astype(np.int64), axis=0))


def _scale_budgets(scales: tuple[float, ...], max_features: int) -> list[int]:
    if not scales or any(not (0 < s <= 1) for s in scales):
        raise TargetModelError(f"model scales must be in (0, 1], got {scales!r}")
    weights = np.maximum(np.square(scales), 1 / 8)
    return [max(1, int(max_features * w / weights.sum())) for w in weights]


def _to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    else:
        raise TargetModelError(f"expected a grey or BGR image, got an array of shape {image.shape}")
    if gray.dtype != np.uint8:
        raise TargetModelError(f"expected an 8-bit image, got dtype {gray.dtype}")
    return gray
