"""Binocular deprojection against closed form: corners projected into a known pair come back where they were."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np

from surgapp_dvrk_calib.stereo_view import triangulate


def test_triangulated_corners_match_the_points_projected_into_the_pair():
    K = np.array([[382.0, 0.0, 321.0], [0.0, 380.0, 238.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.28, 0.08, 0.0, 0.0, 0.0])
    calib = SimpleNamespace(K=K, dist=dist)
    T_left_right = np.eye(4)
    T_left_right[:3, 3] = [0.005, 0.0, 0.0]
    pair = SimpleNamespace(T_left_right=T_left_right)  # triangulate reads only the pair's extrinsic
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.03, -0.02, 0.10], [0.03, 0.02, 0.14], (20, 3))
    pl, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    pr, _ = cv2.projectPoints(X, np.zeros(3), -T_left_right[:3, 3], K, dist)
    ids_l, ids_r = np.arange(20), np.arange(5, 25)  # the right camera misses the first five, finds five others
    px_r = np.vstack([pr.reshape(-1, 2)[5:], np.zeros((5, 2))])
    ids, P = triangulate(ids_l, pl.reshape(-1, 2), ids_r, px_r, calib, calib, pair)
    np.testing.assert_array_equal(ids, np.arange(5, 20))
    np.testing.assert_allclose(P, X[5:20], atol=1e-6)
