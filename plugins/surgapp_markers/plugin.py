"""The markers plugin: detect ArUco markers and boards in a camera stream, estimate and publish their poses.

This is the smallest complete plugin and the template the others follow:

- ``params`` declares the configuration (validated before ``run``), ``devices`` the roles it needs;
- ``run`` reads frames from ``ctx.device("camera")`` until ``max_frames`` or the end of the stream, publishes
  ``T_<camera>_marker_<id>`` and ``T_<camera>_board_<name>`` into ``ctx.frames`` at the frame's stamp, records
  the annotated image through ``ctx.recorder``, publishes visuals for the AR view, honours cancellation;
- it returns ``Results``: per-marker and per-board detection counts and reprojection errors, and, when the
  simulation's ground truth is in the registry, the pose errors (mm / deg).

It is also the tool to check a calibration or a print: a board's pose comes from its whole geometry, so
the board's own markers measured on its plane check the board definition, and a single marker the user
declares to lie in that plane (``coplanar_ids``) is measured there ("apparent size") against
``marker_length_m``: a marker printed at 90 % reads 0.9.  (A lone marker cannot reveal its own scale: a
smaller marker nearer the camera makes the same image.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from surgapp.errors import ConfigError, EndOfStream
from surgapp.geometry import rotation_error_deg, translation_error
from surgapp.plugin import DeviceRole, Param, Plugin, Results
from surgapp.visuals import Mesh, Overlay2D, Text, as_points
from surgapp_markers import detection
from surgapp_markers.boards import BoardSpec, parse_boards

DICTIONARIES = tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))
COPLANAR_DEG = 5.0  # a coplanar_ids marker is measured on a board's plane only when this parallel to it


@dataclass
class _Track:
    """Running statistics of one marker or board over the run."""

    detections: int = 0
    reprojection_px: list = field(default_factory=list)
    ambiguous: int = 0
    translation_mm: list = field(default_factory=list)
    rotation_deg: list = field(default_factory=list)
    apparent_size_mm: list = field(default_factory=list)

    def summary(self, configured_size_mm: float) -> dict:
        out: dict[str, Any] = {"detections": self.detections,
                               "mean_reprojection_px": _mean(self.reprojection_px),
                               "configured_marker_size_mm": configured_size_mm}
        if self.ambiguous:
            out["ambiguous_frames"] = self.ambiguous
        if self.translation_mm:
            out["pose_error"] = {"frames": len(self.translation_mm),
                                 "translation_mm": _describe(self.translation_mm),
                                 "rotation_deg": _describe(self.rotation_deg)}
        if self.apparent_size_mm:
            out["apparent_marker_size_mm"] = _mean(self.apparent_size_mm)
            out["apparent_over_configured"] = _mean(self.apparent_size_mm) / configured_size_mm
        return out


@dataclass(frozen=True)
class _Truth:
    """Where the ground truth of one of our frames lives: ``T_<frame>_ours = T_truth_ours``."""

    frame: str
    T_frame_ours: np.ndarray


class MarkersPlugin(Plugin):
    name = "markers"
    title = "ArUco markers and boards"
    description = ("Detects ArUco markers, grid and ChArUco boards, estimates their poses, publishes them in the "
                   "frame registry and records the annotated images. Use it to check a calibration or a print.")
    params = (
        Param("dictionary", str, "DICT_4X4_50", "ArUco dictionary of the printed markers", choices=DICTIONARIES),
        Param("marker_length_m", float, 0.05, "side of the black square of a single marker", min=1e-4, max=2.0,
              unit="m"),
        Param("ids", list, [], "only these single-marker ids (empty: every id not on a board)"),
        Param("boards", list, [], "boards: tables with name, kind (grid | charuco), cols, rows and lengths (m)"),
        Param("max_frames", int, 300, "stop after this many frames (0: until the stream ends)", min=0),
        Param("refine", str, "edges", "corner refinement: edges (line fits to the marker's edges, the most "
              "accurate), or OpenCV's subpix / contour / none", choices=detection.REFINEMENTS),
        Param("ambiguity_threshold", float, 0.6, "flag a marker pose as ambiguous when the two IPPE solutions' "
              "reprojection errors are closer than this ratio", min=0.0, max=1.0),
        Param("draw_axes", bool, True, "draw each pose's axes on the recorded image"),
        Param("draw_rejected", bool, False, "draw rejected marker candidates in red"),
        Param("axis_length_m", float, 0.0, "length of drawn axes (0: half the marker length)", min=0.0, unit="m"),
        Param("record_every", int, 1, "log every n-th annotated image to the recording", min=1),
        Param("coplanar_ids", list, [], "single markers that lie in a board's plane (taped onto the board): "
              "each is measured on that plane to check its printed size against marker_length_m"),
        Param("truth", dict, {}, "ground-truth frames for evaluation: {marker_3 = \"tag3\", board_calib = "
              "\"charuco\"}; found automatically in a simulation"),
    )
    devices = (DeviceRole("camera", "camera", help="any camera: sim, opencv, playback, igtl"),)
    panel = None

    def validate(self, params: Any) -> dict:
        config = super().validate(params)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config["dictionary"]))
        parse_boards(config["boards"], dictionary)
        for key in ("ids", "coplanar_ids"):
            if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in config[key]):
                raise ConfigError(f"params.{key}: expected marker ids (integers >= 0), got {config[key]!r}")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in config["truth"].items()):
            raise ConfigError("params.truth: expected a table of frame names, e.g. {marker_3 = \"tag3\"}")
        return config

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(rrb.Horizontal(rrb.Spatial2DView(origin="markers", name="detections"),
                                            rrb.Spatial3DView(origin="world", name="poses"),
                                            rrb.TimeSeriesView(origin="markers/stats", name="errors")))

    # ------------------------------------------------------------------------------------------ run

    def run(self, ctx: Any, config: dict) -> Results:
        config = self.validate(config)
        camera = ctx.device("camera")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config["dictionary"]))
        detector = detection.make_detector(dictionary, config["refine"])
        specs = parse_boards(config["boards"], dictionary)
        boards = [(spec, spec.make(dictionary)) for spec in specs]
        charuco = {spec.name: cv2.aruco.CharucoDetector(board) for spec, board in boards if spec.kind == "charuco"}
        board_ids = np.concatenate([spec.ids for spec in specs]) if specs else np.zeros(0, np.int32)
        wanted = set(config["ids"])
        length = config["marker_length_m"]
        axis = config["axis_length_m"] or length / 2
        truth = _truth_frames(ctx, config, specs)
        tracks: dict[str, _Track] = {}
        approximate = bool(getattr(getattr(camera, "calibration", None), "approximate", False))
        if approximate:
            ctx.log.warning("markers: the camera's intrinsics are approximate; poses and sizes are not metric")
        if config["max_frames"]:
            ctx.progress.total(config["max_frames"])

        n = seen = 0
        while config["max_frames"] == 0 or n < config["max_frames"]:
            ctx.check_cancelled()
            try:
                frame = camera.grab()
            except EndOfStream as end:
                ctx.log.info("markers: %s", end)
                break
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
            corners, ids, rejected = detection.detect(detector, gray, edges=config["refine"] == "edges",
                                                      K=frame.K, dist=frame.dist)
            singles = [i for i, mid in enumerate(ids) if (mid in wanted if wanted else mid not in board_ids)]
            markers = [p for i in singles
                       if (p := detection.marker_pose(ids[i], corners[i], length, frame.K, frame.dist)) is not None]
            found = [p for spec, board in boards
                     if (p := detection.board_pose(spec.name, board, corners, ids, frame.K, frame.dist, gray,
                                                   charuco.get(spec.name))) is not None]
            self._publish(ctx, frame, markers, found)
            self._update(ctx, frame, markers, found, specs, corners, ids, config, truth, tracks)
            if n % config["record_every"] == 0:
                axes = [(p.T, axis) for p in markers] + [(p.T, 2 * axis) for p in found]
                image = detection.draw(frame.image, corners, ids, frame.K, frame.dist,
                                       axes if config["draw_axes"] else [],
                                       rejected if config["draw_rejected"] else None)
                self._record(ctx, n, frame, image, markers, found)
            self._show(ctx, frame, markers, found, corners, ids, length)
            seen += bool(markers or found)
            n += 1
            ctx.progress.advance()

        return self._results(n, seen, camera, approximate, length, specs, tracks, truth)

    # ------------------------------------------------------------------------------------- per frame

    @staticmethod
    def _publish(ctx: Any, frame: Any, markers: list, boards: list) -> None:
        for p in markers:
            ctx.frames.set(frame.frame, f"marker_{p.id}", p.T, stamp=frame.stamp, source="markers",
                           meta={"reprojection_px": p.reprojection_px, "ambiguity": p.ambiguity})
        for b in boards:
            ctx.frames.set(frame.frame, f"board_{b.name}", b.T, stamp=frame.stamp, source="markers",
                           meta={"reprojection_px": b.reprojection_px, "points": len(b.object_points)})

    @staticmethod
    def _update(ctx: Any, frame: Any, markers: list, boards: list, specs: tuple[BoardSpec, ...],
                corners: list, ids: np.ndarray, config: dict, truth: dict, tracks: dict) -> None:
        estimates = [(f"marker_{p.id}", p.T) for p in markers] + [(f"board_{b.name}", b.T) for b in boards]
        for p in markers:
            t = tracks.setdefault(f"marker_{p.id}", _Track())
            t.detections += 1
            t.reprojection_px.append(p.reprojection_px)
            t.ambiguous += p.ambiguity > config["ambiguity_threshold"]
        spec_by_name = {s.name: s for s in specs}
        for b in boards:
            t = tracks.setdefault(f"board_{b.name}", _Track())
            t.detections += 1
            t.reprojection_px.append(b.reprojection_px)
            # The board's own markers measured on its plane: checks marker_length_m of the board definition.
            own = [detection.side_lengths_on_plane(corners[i], b.T, frame.K, frame.dist).mean()
                   for i in np.flatnonzero(np.isin(ids, spec_by_name[b.name].ids))]
            t.apparent_size_mm.extend(1000.0 * np.asarray(own))
            # Single markers the user placed in the board's plane: their true printed size.
            for p in markers:
                if p.id in config["coplanar_ids"] and _angle_deg(p.T[:3, 2], -b.T[:3, 2]) < COPLANAR_DEG:
                    side = detection.side_lengths_on_plane(p.corners, b.T, frame.K, frame.dist).mean()
                    tracks[f"marker_{p.id}"].apparent_size_mm.append(1000.0 * side)
        for key, T in estimates:
            if key not in truth:
                continue
            T_true = _true_pose(ctx, frame, truth[key])
            if T_true is None:
                continue
            tracks[key].translation_mm.append(1000.0 * translation_error(T, T_true))
            tracks[key].rotation_deg.append(rotation_error_deg(T, T_true))

    @staticmethod
    def _record(ctx: Any, n: int, frame: Any, image: np.ndarray, markers: list, boards: list) -> None:
        rec = ctx.recorder
        rec.set_frame(n)
        rec.set_time(frame.stamp)
        rec.log_image(f"markers/{frame.frame}", image, K=frame.K)
        if markers:
            rec.log_points2d(f"markers/{frame.frame}/corners", np.concatenate([p.corners for p in markers]),
                             labels=[str(p.id) for p in markers for _ in range(4)])
        errors = [p.reprojection_px for p in markers] + [b.reprojection_px for b in boards]
        rec.log_scalar("markers/stats/detected", float(len(markers) + len(boards)))
        if errors:
            rec.log_scalar("markers/stats/reprojection_px", float(np.mean(errors)))

    @staticmethod
    def _show(ctx: Any, frame: Any, markers: list, boards: list, corners: list, ids: np.ndarray,
              length: float) -> None:
        sink = ctx.visuals
        if sink is None:
            return
        for p in markers:
            key = f"markers/marker_{p.id}"
            sink.put(Mesh(key=key, frame=f"marker_{p.id}", primitive="axes", size=(length,)),
                     Mesh(key=f"{key}/face", frame=f"marker_{p.id}", primitive="box",
                          size=(length, length, 0.0005), color=(0.1, 0.8, 0.3), opacity=0.35))
        for b in boards:
            sink.put(Mesh(key=f"markers/board_{b.name}", frame=f"board_{b.name}", primitive="axes",
                          size=(2 * length,)))
        sink.put(Overlay2D(key="markers/outlines", camera=frame.frame,
                           lines=tuple(as_points(np.vstack([c, c[:1]])) for c in corners),
                           label=f"{len(ids)} markers"),
                 Text(key="markers/status", text=f"frame {frame.index}: {len(markers)} markers, "
                                                 f"{len(boards)} boards"))
        sink.show_frame(frame)

    # ------------------------------------------------------------------------------------------ results

    @staticmethod
    def _results(n: int, seen: int, camera: Any, approximate: bool, length: float,
                 specs: tuple[BoardSpec, ...], tracks: dict[str, _Track], truth: dict) -> Results:
        markers = {k: t.summary(1000.0 * length) for k, t in sorted(tracks.items()) if k.startswith("marker_")}
        boards = {f"board_{s.name}": tracks[f"board_{s.name}"].summary(1000.0 * s.marker_length)
                  for s in specs if f"board_{s.name}" in tracks}
        data = {"frames": n, "frames_with_detections": seen, "camera": getattr(camera, "frame", ""),
                "approximate_intrinsics": approximate, "markers": markers, "boards": boards,
                "truth_frames": {k: v.frame for k, v in truth.items()}}
        errors = [e for t in tracks.values() for e in t.reprojection_px]
        t_err = [e for t in tracks.values() for e in t.translation_mm]
        r_err = [e for t in tracks.values() for e in t.rotation_deg]
        metrics: dict[str, Any] = {"frames": n, "detections": sum(t.detections for t in tracks.values()),
                                   "mean_reprojection_px": _mean(errors)}
        if t_err:
            metrics["median_translation_error_mm"] = float(np.median(t_err))
            metrics["median_rotation_error_deg"] = float(np.median(r_err))
        return Results(data=data, metrics=metrics)


# ---------------------------------------------------------------------------------------------- helpers


def _truth_frames(ctx: Any, config: dict, specs: tuple[BoardSpec, ...]) -> dict[str, _Truth]:
    """Our frame name -> where its ground truth is: the ``truth`` parameter, else the simulation's targets.

    A simulated ArUco target's frame is the marker frame; a ChArUco target's frame is the board centre, so
    the board frame is ``T_centred_board`` from it (surgapp.sim.textures documents the target frame).
    """
    by_board = {f"board_{s.name}": s for s in specs}
    out: dict[str, _Truth] = {}
    for ours, frame in config["truth"].items():
        spec = by_board.get(ours)
        out[ours] = _Truth(frame, spec.T_centred_board() if spec else np.eye(4))
    world = getattr(ctx, "world", None)
    if world is None:
        return out
    for name in world.bodies():
        body = world.body(name)
        tex = getattr(body, "texture", None)
        if tex is None or tex.meta.get("dictionary") != config["dictionary"]:
            continue
        if tex.kind == "aruco":
            out.setdefault(f"marker_{tex.meta['id']}", _Truth(name, np.eye(4)))
        elif tex.kind == "charuco":
            for s in specs:
                if s.kind == "charuco" and (s.cols, s.rows) == (tex.meta["cols"], tex.meta["rows"]) \
                        and s.first_id == 0:
                    out.setdefault(f"board_{s.name}", _Truth(name, s.T_centred_board()))
    return out


def _true_pose(ctx: Any, frame: Any, truth: _Truth) -> np.ndarray | None:
    """Ground-truth ``T_camera_ours`` at the frame's stamp, or None when the registry cannot say."""
    try:
        T = ctx.frames.lookup(frame.frame, truth.frame, stamp=frame.stamp)
    except Exception as exc:  # the registry's FrameError family: no path / no data at that stamp
        ctx.log.debug("markers: no ground truth %s at %.3f: %s", truth.frame, frame.stamp, exc)
        return None
    return np.asarray(T) @ truth.T_frame_ours


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _describe(values: list) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()),
            "rms": float(np.sqrt(np.mean(v ** 2)))}
