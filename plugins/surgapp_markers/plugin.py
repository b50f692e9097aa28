"""The markers plugin: detect ArUco markers and boards in a camera stream, estimate and publish their poses.

This is the smallest complete plugin and the template the others follow:

- ``params`` declares the configuration (validated before ``run``), ``devices`` the roles it needs;
- ``run`` reads frames from ``ctx.device("camera")`` until ``max_frames`` or the end of the stream, and per
  frame: detects (``detection``), publishes ``T_<camera>_marker_<id>`` / ``T_<camera>_board_<name>`` into
  ``ctx.frames`` at the frame's stamp, measures (``evaluation``), records the annotated image through
  ``ctx.recorder`` and publishes visuals for the GUI's AR view; it honours ``ctx.check_cancelled()``;
- it returns ``Results``: per-marker and per-board detection counts and reprojection errors, the pose
  errors (mm / deg) when the simulation's ground truth is in the registry, and marker sizes measured on
  a board's plane (the print-scale check).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results

if TYPE_CHECKING:  # imported in run(): listing plugins must not load OpenCV (see surgapp.plugin.contract)
    import cv2

    from surgapp.vision import detection

#: OpenCV's predefined ArUco dictionaries (cv2.aruco.DICT_*), named here so the module needs no OpenCV.
DICTIONARIES = tuple(sorted(
    [f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)]
    + ["DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_16H5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_25H9",
       "DICT_APRILTAG_36h10", "DICT_APRILTAG_36H10", "DICT_APRILTAG_36h11", "DICT_APRILTAG_36H11",
       "DICT_ARUCO_MIP_36h12", "DICT_ARUCO_MIP_36H12"]))
#: surgapp.vision.detection.REFINEMENTS, for the same reason
REFINEMENTS = ("edges", "subpix", "contour", "none")


class MarkersPlugin(Plugin):
    name = "markers"
    title = "ArUco markers and boards"
    description = ("Detects ArUco markers, grid and ChArUco boards, estimates their poses, publishes them in the "
                   "frame registry and records the annotated images. Use it to check a calibration or a print.")
    params = (
        Param("dictionary", str, "DICT_4X4_50", "ArUco dictionary of the printed markers", choices=DICTIONARIES),
        Param("marker_length_m", float, 0.05, "side of the black square of a single marker", min=1e-4, max=2.0,
              unit="m"),
        Param("ids", list, [], "only these single-marker ids (empty: every id not on a board)", item=int, min=0),
        Param("boards", list, [], "boards: tables with name, kind (grid | charuco), cols, rows and lengths (m)",
              item=dict),
        Param("max_frames", int, 300, "stop after this many frames (0: until the stream ends)", min=0),
        Param("refine", str, "edges", "corner refinement: edges (line fits to the marker's edges, the most "
              "accurate), or OpenCV's subpix / contour / none", choices=REFINEMENTS),
        Param("ambiguity_threshold", float, 0.6, "count a marker pose as ambiguous when the two IPPE solutions' "
              "reprojection errors are closer than this ratio", min=0.0, max=1.0),
        Param("draw_axes", bool, True, "draw each pose's axes on the recorded image"),
        Param("draw_rejected", bool, False, "draw rejected marker candidates in red"),
        Param("axis_length_m", float, 0.0, "length of drawn axes (0: half the marker length)", min=0.0, max=2.0,
              unit="m"),
        Param("record_every", int, 1, "log every n-th annotated image to the recording", min=1),
        Param("coplanar_ids", list, [], "single markers that lie in a board's plane (taped onto the board): "
              "each is measured on that plane to check its printed size against marker_length_m", item=int, min=0),
        Param("truth", dict, {}, "ground-truth frames for evaluation: {marker_3 = \"tag3\", board_calib = "
              "\"charuco\"}; found automatically in a simulation"),
    )
    devices = (DeviceRole("camera", "camera", help="any camera: sim, opencv, playback, igtl"),)
    panel = "surgapp_markers.panel:create"
    requires = ("numpy", "cv2", "surgapp.vision.detection", "surgapp_markers.evaluation")

    def validate(self, params: Any) -> dict:
        from surgapp.vision.boards import parse_boards
        config = super().validate(params)
        parse_boards(config["boards"], _dictionary(config))
        if not all(isinstance(v, str) for v in config["truth"].values()):
            raise ConfigError("params.truth: expected a table of frame names, e.g. {marker_3 = \"tag3\"}")
        return config

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(rrb.Horizontal(rrb.Spatial2DView(origin="markers", name="detections"),
                                            rrb.Spatial3DView(origin="world", name="poses"),
                                            rrb.TimeSeriesView(origin="markers/stats", name="errors")))

    def run(self, ctx: Any, config: dict) -> Results:
        from surgapp.vision import detection
        from surgapp.vision.boards import parse_boards
        from surgapp_markers.evaluation import Evaluation, truth_frames

        camera = ctx.device("camera")
        specs = parse_boards(config["boards"], _dictionary(config))
        detect = detection.FrameDetector(_dictionary(config), config["marker_length_m"], specs,
                                         refine=config["refine"], ids=tuple(config["ids"]))
        truth = truth_frames(ctx.world, config["truth"], config["dictionary"], specs)
        evaluation = Evaluation(ctx.frames, truth, specs, ambiguity_threshold=config["ambiguity_threshold"],
                                coplanar_ids=set(config["coplanar_ids"]), log=ctx.log)
        view = _View(ctx, config)
        approximate = bool(camera.calibration.approximate)
        if approximate:
            ctx.log.warning("markers: the camera's intrinsics are approximate; poses and sizes are not metric")

        n = seen = 0
        for frame in ctx.frames_of("camera", config["max_frames"]):
            found = detect(frame.image, frame.K, frame.dist)
            for child, T in found.poses():
                ctx.frames.set(frame.frame, child, T, stamp=frame.stamp, source="markers")
            evaluation.add(frame, found)
            seen += bool(found.markers or found.boards)
            view.show(frame, found, seen)  # before recording: the live view should not wait for the JPEG
            if n % config["record_every"] == 0:
                view.record(n, frame, found)
            n += 1

        markers, boards, metrics = evaluation.summary(config["marker_length_m"])
        data = {"frames": n, "frames_with_detections": seen, "camera": getattr(camera, "frame", ""),
                "approximate_intrinsics": approximate, "markers": markers, "boards": boards,
                "truth_frames": {k: v.frame for k, v in truth.items()}}
        return Results(data=data, metrics={"frames": n, **metrics})


def _dictionary(config: dict) -> "cv2.aruco.Dictionary":
    from surgapp.vision.boards import aruco_dictionary
    return aruco_dictionary(config["dictionary"])


class _View:
    """What a user sees: the annotated image and statistics in the recording, visuals in the AR view."""

    def __init__(self, ctx: Any, config: dict) -> None:
        self.recorder, self.sink = ctx.recorder, ctx.visuals
        self.length = config["marker_length_m"]
        self.axis = config["axis_length_m"] or self.length / 2
        self.draw_axes, self.draw_rejected = config["draw_axes"], config["draw_rejected"]
        self._shown: dict = {}  # key -> the item last shown: an unchanged item is handed on as the same object

    def record(self, n: int, frame: Any, found: "detection.Detections") -> None:
        import numpy as np

        from surgapp.vision import detection
        axes = [(p.T, self.axis) for p in found.markers] + [(b.T, 2 * self.axis) for b in found.boards]
        image = detection.draw(frame.image, found.corners, found.ids, frame.K, frame.dist,
                               axes if self.draw_axes else [], found.rejected if self.draw_rejected else None)
        rec = self.recorder
        rec.set_frame(n)
        rec.set_time(frame.stamp)
        rec.log_image(f"markers/{frame.frame}", image, K=frame.K)
        if found.markers:
            rec.log_points2d(f"markers/{frame.frame}/corners", np.concatenate([p.corners for p in found.markers]),
                             labels=[str(p.id) for p in found.markers for _ in range(4)])
        rec.log_scalar("markers/stats/detected", float(len(found.markers) + len(found.boards)))
        errors = [p.reprojection_px for p in found.markers] + [b.reprojection_px for b in found.boards]
        if errors:
            rec.log_scalar("markers/stats/reprojection_px", float(np.mean(errors)))

    def show(self, frame: Any, found: "detection.Detections", seen: int) -> None:
        """Axes and a translucent face on each marker, axes on each board, and the run's state as a Status;
        what is no longer seen goes away."""
        if self.sink is None:
            return
        import numpy as np

        from surgapp.plugin.visuals import Mesh, Overlay2D, Status, Text, as_points
        items: list = []
        for p in found.markers:
            key, child = f"markers/marker_{p.id}", f"marker_{p.id}"
            items += [Mesh(key=key, frame=child, primitive="axes", size=(self.length,)),
                      Mesh(key=f"{key}/face", frame=child, primitive="box", size=(self.length, self.length, 5e-4),
                           color=(0.1, 0.8, 0.3), opacity=0.35)]
        items += [Mesh(key=f"markers/board_{b.name}", frame=f"board_{b.name}", primitive="axes",
                       size=(2 * self.length,)) for b in found.boards]
        # Each single marker's id at its first corner (an overlay's label sits at its first point; one
        # label for all outlines would look like the first marker's).
        items += [Overlay2D(key=f"markers/marker_{p.id}/id", camera=frame.frame, label=str(p.id),
                            lines=(as_points(p.corners[:1].repeat(2, axis=0)),)) for p in found.markers]
        errors = [p.reprojection_px for p in found.markers] + [b.reprojection_px for b in found.boards]
        status = Status(key="markers/status", title="markers",
                        fields={"frame": int(frame.index), "markers": len(found.markers), "boards": len(found.boards),
                                "frames_with_detections": int(seen),
                                "reprojection_px": float(np.mean(errors)) if errors else float("nan")},
                        level="ok" if found.markers or found.boards else "warn")
        items += [Overlay2D(key="markers/outlines", camera=frame.frame,
                            lines=tuple(as_points(np.vstack([c, c[:1]])) for c in found.corners)),
                  Text(key="markers/text", text=f"frame {frame.index}: {len(found.markers)} markers, "
                                                f"{len(found.boards)} boards"),
                  status]
        self.sink.replace("markers/", [self._same(it) for it in items], frame=frame)

    def _same(self, item: Any) -> Any:
        """``item``, or the equal one shown before: the recording's mirror of the visuals logs only items
        that are new objects, so a marker's axes are logged once, not every frame."""
        prev = self._shown.get(item.key)
        if prev == item:
            return prev
        self._shown[item.key] = item
        return item
