"""What the markers plugin measures over a run: detections, reprojection errors, pose errors against ground
truth (when the registry has it) and marker sizes measured on a board's plane."""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from surgapp.frames import FrameError
from surgapp.vision import detection
from surgapp.vision.boards import BoardSpec
from surgapp.vision.errors import pose_error

COPLANAR_DEG = 5.0  # a coplanar_ids marker is measured on a board's plane only when this parallel to it


@dataclass(frozen=True)
class Truth:
    """Where the ground truth of one of our frames lives: ``T_<frame>_ours = T_frame_ours``."""

    frame: str
    T_frame_ours: np.ndarray


@dataclass
class RunningMean:
    """Count and sum of a series of which only the mean is reported: constant memory however long the run."""

    n: int = 0
    total: float = 0.0

    def add(self, values: Any) -> None:
        v = np.asarray(values, dtype=float).ravel()
        self.n += v.size
        self.total += float(v.sum())

    @property
    def mean(self) -> float | None:
        return self.total / self.n if self.n else None


@dataclass
class Track:
    """Running statistics of one marker or board over the run.  Pose errors are kept whole for their median,
    as 8-byte floats (an hour at 30 Hz is ~1 MiB per track); the rest as running means."""

    detections: int = 0
    reprojection_px: RunningMean = field(default_factory=RunningMean)
    ambiguous: int = 0
    translation_mm: array = field(default_factory=lambda: array("d"))
    rotation_deg: array = field(default_factory=lambda: array("d"))
    apparent_size_mm: RunningMean = field(default_factory=RunningMean)

    def summary(self, configured_size_mm: float) -> dict:
        out: dict[str, Any] = {"detections": self.detections,
                               "mean_reprojection_px": self.reprojection_px.mean,
                               "configured_marker_size_mm": configured_size_mm}
        if self.ambiguous:
            out["ambiguous_frames"] = self.ambiguous
        if self.translation_mm:
            out["pose_error"] = {"frames": len(self.translation_mm),
                                 "translation_mm": describe(self.translation_mm),
                                 "rotation_deg": describe(self.rotation_deg)}
        if self.apparent_size_mm.n:
            out["apparent_marker_size_mm"] = self.apparent_size_mm.mean
            out["apparent_over_configured"] = self.apparent_size_mm.mean / configured_size_mm
        return out


class Evaluation:
    """Accumulates per-frame detections into per-marker / per-board statistics."""

    def __init__(self, frames: Any, truth: dict[str, Truth], specs: tuple[BoardSpec, ...], *,
                 ambiguity_threshold: float, coplanar_ids: set[int], log: Any) -> None:
        self.frames, self.truth, self.specs = frames, truth, {s.name: s for s in specs}
        self.ambiguity_threshold, self.coplanar_ids, self.log = ambiguity_threshold, coplanar_ids, log
        self.tracks: dict[str, Track] = {}

    def add(self, frame: Any, found: "detection.Detections") -> None:
        for p in found.markers:
            t = self._track(f"marker_{p.id}")
            t.reprojection_px.add(p.reprojection_px)
            t.ambiguous += p.ambiguity > self.ambiguity_threshold
        for b in found.boards:
            t = self._track(f"board_{b.name}")
            t.reprojection_px.add(b.reprojection_px)
            self._measure_sizes(frame, found, b)
        for key, T in found.poses():
            if key in self.truth and (T_true := self._true_pose(frame, self.truth[key])) is not None:
                error = pose_error(T, T_true)
                self.tracks[key].translation_mm.append(error.translation_mm)
                self.tracks[key].rotation_deg.append(error.rotation_deg)

    def _track(self, key: str) -> Track:
        t = self.tracks.setdefault(key, Track())
        t.detections += 1
        return t

    def _measure_sizes(self, frame: Any, found: "detection.Detections", board: "detection.BoardPose") -> None:
        """Marker sides measured on the board's plane, whose pose comes from the board's whole geometry.

        The board's own markers check the board definition; a single marker the user declared coplanar
        (taped onto the board) gets its true printed size.  A lone marker cannot reveal its own scale: a
        smaller marker nearer the camera makes the same image.
        """
        K, dist = frame.K, frame.dist
        own = np.flatnonzero(np.isin(found.ids, self.specs[board.name].ids))
        index = {int(mid): i for i, mid in enumerate(found.ids)}
        coplanar = [p for p in found.markers
                    if p.id in self.coplanar_ids and _angle_deg(p.T[:3, 2], -board.T[:3, 2]) < COPLANAR_DEG]
        corners = self._edge_fitted(frame, found, [*own, *(index[p.id] for p in coplanar)])
        sides = [detection.side_lengths_on_plane(corners[i], board.T, K, dist).mean() for i in own]
        self.tracks[f"board_{board.name}"].apparent_size_mm.add(1000.0 * np.asarray(sides))
        for p in coplanar:
            side = detection.side_lengths_on_plane(corners[index[p.id]], board.T, K, dist).mean()
            self.tracks[f"marker_{p.id}"].apparent_size_mm.add(1000.0 * side)

    @staticmethod
    def _edge_fitted(frame: Any, found: "detection.Detections", wanted: list) -> dict:
        """Corners of the markers ``wanted`` (indices into ``found.corners``) fitted on their edges.

        Detection fits corners on the edges only where a pose uses them (not a ChArUco board's markers);
        OpenCV's own corners sit ~0.2 px inside a marker and read a correct print ~1 % small.  The others are
        fitted here, all in one pass."""
        todo = sorted({int(i) for i in wanted} - set(found.refined))
        out = {int(i): found.corners[i] for i in wanted if i in found.refined}
        if todo:
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY) if frame.image.ndim == 3 else frame.image
            fitted = detection.refine_markers_on_edges(gray, np.stack([found.corners[i] for i in todo]),
                                                       frame.K, frame.dist)
            out.update(zip(todo, fitted))
        return out

    def _true_pose(self, frame: Any, truth: Truth) -> np.ndarray | None:
        """Ground-truth ``T_camera_ours`` at the frame's stamp, or None when the registry cannot say."""
        try:
            T = self.frames.lookup(frame.frame, truth.frame, stamp=frame.stamp)
        except FrameError as exc:
            self.log.debug("markers: no ground truth %s at %.3f: %s", truth.frame, frame.stamp, exc)
            return None
        return np.asarray(T) @ truth.T_frame_ours

    def summary(self, marker_length: float) -> tuple[dict, dict, dict]:
        """(markers, boards, metrics) for the run's results."""
        markers = {k: t.summary(1000.0 * marker_length) for k, t in sorted(self.tracks.items())
                   if k.startswith("marker_")}
        boards = {f"board_{n}": self.tracks[f"board_{n}"].summary(1000.0 * s.marker_length)
                  for n, s in self.specs.items() if f"board_{n}" in self.tracks}
        t_err = [e for t in self.tracks.values() for e in t.translation_mm]
        r_err = [e for t in self.tracks.values() for e in t.rotation_deg]
        metrics: dict[str, Any] = {"detections": sum(t.detections for t in self.tracks.values()),
                                   "mean_reprojection_px": _pooled_mean([t.reprojection_px
                                                                         for t in self.tracks.values()])}
        if t_err:
            metrics["median_translation_error_mm"] = float(np.median(t_err))
            metrics["median_rotation_error_deg"] = float(np.median(r_err))
        return markers, boards, metrics


def truth_frames(world: Any, explicit: dict[str, str], dictionary: str,
                 specs: tuple[BoardSpec, ...]) -> dict[str, Truth]:
    """Our frame name -> where its ground truth is: the ``truth`` parameter, then the simulation's targets.

    A simulated ArUco target's frame is the marker frame; a ChArUco target's frame is the board centre
    (surgapp.sim.textures documents the target frame), so the board frame is ``T_centred_board`` from it.
    Explicit board truth frames are taken to be such centred target frames too.
    """
    by_board = {f"board_{s.name}": s for s in specs}
    out = {ours: Truth(frame, by_board[ours].T_centred_board() if ours in by_board else np.eye(4))
           for ours, frame in explicit.items()}
    if world is None:
        return out
    for name in world.bodies():
        tex = getattr(world.body(name), "texture", None)
        if tex is None or tex.meta.get("dictionary") != dictionary:
            continue
        if tex.kind == "aruco":
            out.setdefault(f"marker_{tex.meta['id']}", Truth(name, np.eye(4)))
        elif tex.kind == "charuco":
            for s in specs:
                if s.kind == "charuco" and s.first_id == 0 and (s.cols, s.rows) == (tex.meta["cols"], tex.meta["rows"]):
                    out.setdefault(f"board_{s.name}", Truth(name, s.T_centred_board()))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _pooled_mean(series: list[RunningMean]) -> float | None:
    n = sum(m.n for m in series)
    return sum(m.total for m in series) / n if n else None


def describe(values: list) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()),
            "rms": float(np.sqrt(np.mean(v ** 2)))}
