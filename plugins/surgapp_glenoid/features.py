"""Feature detectors the pose pipeline supports, created by name (OpenCV 5 locations)."""

from __future__ import annotations

import cv2

from surgapp.errors import ConfigError

DETECTORS: tuple[str, ...] = ("SIFT", "KAZE", "AKAZE", "ORB")
BINARY_DETECTORS = frozenset({"AKAZE", "ORB"})


def make_detector(name: str, *, max_features: int = 2000) -> cv2.Feature2D:
    """A detector+descriptor by name.  ``max_features`` caps SIFT and ORB inside OpenCV; KAZE and
    AKAZE have no cap of their own, so callers keep the strongest responses (see ``strongest``)."""
    key = name.upper()
    if key == "SIFT":
        # precise upscale: without it OpenCV's doubled first octave shifts every keypoint by +0.25 px,
        # which does not cancel between a model detected at another scale and the frame
        return cv2.SIFT_create(nfeatures=int(max_features), enable_precise_upscale=True)
    if key == "ORB":
        return cv2.ORB_create(nfeatures=int(max_features))
    if key == "KAZE":
        return cv2.xfeatures2d.KAZE_create()
    if key == "AKAZE":
        return cv2.xfeatures2d.AKAZE_create()
    raise ConfigError(f"unknown feature detector {name!r}; choose one of {', '.join(DETECTORS)}")


def canonical_detector(name: str) -> str:
    key = name.upper()
    if key not in DETECTORS:
        raise ConfigError(f"unknown feature detector {name!r}; choose one of {', '.join(DETECTORS)}")
    return key


def matcher_norm(detector: str) -> int:
    """Hamming distance for binary descriptors (AKAZE, ORB), L2 for float ones (SIFT, KAZE)."""
    return cv2.NORM_HAMMING if canonical_detector(detector) in BINARY_DETECTORS else cv2.NORM_L2


def detect(detector: cv2.Feature2D, gray, max_features: int):
    """Keypoints and descriptors of ``gray``, at most ``max_features`` of the strongest responses."""
    keypoints, descriptors = detector.detectAndCompute(gray, None)
    if descriptors is None or len(keypoints) == 0:
        return (), None
    if len(keypoints) > max_features:
        order = sorted(range(len(keypoints)), key=lambda i: -keypoints[i].response)[:max_features]
        keypoints = tuple(keypoints[i] for i in order)
        descriptors = descriptors[order]
    return keypoints, descriptors
