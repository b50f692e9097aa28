"""The needle_ar plugin (paper 003, "Endoscopic navigation for minimally invasive suturing"): tracks a green
circular needle in endoscope video, estimates its 3D pose from its image ellipse with the two-fold ambiguity
resolved, validates it over time, draws augmented cues, puts it in world coordinates through a tracked
endoscope and cuts its plane with a registered organ mesh.

Two methods run on the same frames and are always reported side by side: ``paper`` (the paper's choices)
and ``ours`` (the default: ellipse through the wire's centre line, candidates scored by how they explain the
image plus temporal continuity).  ``method`` picks the one published in the registry and drawn.

This module stays light (stdlib and surgapp.plugin only); the algorithm is imported in ``run``.
"""

from __future__ import annotations

from typing import Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results


class NeedleARPlugin(Plugin):
    name = "needle_ar"
    title = "Endoscopic needle tracking and AR (paper 003)"
    description = ("Tracks a green suturing needle in endoscope video: HSI segmentation, ellipse, 3D circle pose "
                   "with its ambiguity resolved, temporal validation, augmented cues, hybrid tracking with an "
                   "external tracker and the needle-plane / organ-mesh navigation aid.")
    params = (
        Param("method", str, "ours", "the method published and drawn (both are always run and reported)",
              choices=("ours", "paper")),
        Param("radius_mm", float, 8.5, "needle radius", unit="mm"),
        Param("wire_mm", float, 1.0, "wire diameter", unit="mm"),
        Param("arc_deg", float, 180.0, "angle of the needle's circular arc", unit="deg"),
        Param("h_min", float, 65.0, "lowest HSI hue of the needle", unit="deg"),
        Param("h_max", float, 160.0, "highest HSI hue of the needle", unit="deg"),
        Param("s_min", float, 0.15, "lowest HSI saturation (0-1): removes specular highlights"),
        Param("i_min", float, 0.06, "lowest HSI intensity (0-1): removes dark areas"),
        Param("min_area_px", int, 100, "components smaller than this are dropped", min=1),
        Param("search_px", int, 200, "side of the central start-up search area (paper)", min=10),
        Param("margin_px", float, 50.0, "search window growth around the needle", min=0.0, unit="px"),
        Param("max_change", float, 0.3, "largest relative change of x0, y0, a, b between frames", min=0.0),
        Param("lambda_ratio", float, 10.0, "homography scale-factor ratio above which its normal is not trusted",
              min=1.0),
        Param("working_range_mm", list, [15.0, 120.0], "ours: depths (min, max) of the needle's centre a pose may "
              "have (outside: discarded)", item=float, min_len=2, max_len=2),
        Param("grasp_fraction", float, 1 / 3, "ours: where the gripper holds the needle, as a fraction of the arc "
              "from the tail (the paper's fixed grasp at one third; its jaws' gap in the wire is an extra point); "
              "0: no gripper cue", min=0.0, max=1.0),
        Param("ring_fraction", float, 0.0, "ours: a coloured ring on the needle at this fraction of the arc from "
              "the tail (an extra point); 0: no ring", min=0.0, max=1.0),
        Param("ring_hue", list, [200.0, 260.0], "ours: the ring's HSI hue range (deg)", item=float, min_len=2,
              max_len=2),
        Param("max_frames", int, 0, "stop after this many frames (0: until the stream or the sequences end)", min=0),
        Param("sequences", list, [], "named stretches of the stream: [{name, start_s, end_s}]", item=dict),
        Param("no_green_frames", int, 90, "fail, with the hue histogram recorded, when no green was found in "
              "this many frames from the start", min=1),
        Param("mesh", str, "", "registered organ mesh: a file (OBJ/STL/PLY/VTK) or sim:<organ body>; empty: none"),
        Param("mesh_frame", str, "organ", "registry frame the mesh is registered in"),
        Param("mesh_scale", float, 1.0, "mesh file units to metres (0.001 for mm)", min=1e-9),
        Param("tracker_tool", str, "", "the tracked endoscope marker's tool name (empty: no hybrid tracking)"),
        Param("hand_eye", str, "", "frames file holding the camera-to-marker transform (camera_calib hand-eye); "
              "empty in simulation: the camera's mount"),
        Param("max_age_s", float, 0.1, "a world pose from an older tracker sample is stale", min=0.0, unit="s"),
        Param("experiments", bool, True, "run the paper's accuracy experiments (simulation only)"),
        Param("experiment_frames", int, 1, "frames averaged per experiment position", min=1),
        Param("record_every", int, 1, "record every n-th annotated frame", min=1),
        Param("full_frame_every", int, 10, "time a full-frame search every n-th frame", min=1),
        Param("needle_body", str, "needle", "the simulated needle body (ground truth)"),
    )
    devices = (DeviceRole("camera", "camera", help="the calibrated endoscope: sim, opencv, playback"),
               DeviceRole("tracker", "tracker", optional=True, help="tracks the endoscope's marker (hybrid)"))
    panel = "surgapp_needle_ar.panel:create"
    requires = ("numpy", "cv2", "vtk", "surgapp_needle_ar.runner")

    def validate(self, params: Any) -> dict:
        config = super().validate(params)
        for key, what in (("radius_mm", "needle radius"), ("wire_mm", "wire diameter"), ("arc_deg", "arc angle")):
            if not config[key] > 0:
                raise ConfigError(f"params.{key}: the {what} must be positive, got {config[key]!r}")
        if config["arc_deg"] > 360:
            raise ConfigError(f"params.arc_deg: at most 360 degrees, got {config['arc_deg']!r}")
        if config["wire_mm"] >= config["radius_mm"]:
            raise ConfigError(f"params.wire_mm: the wire ({config['wire_mm']} mm) must be thinner than the radius "
                              f"({config['radius_mm']} mm)")
        for key, hi in (("h_min", 360.0), ("h_max", 360.0), ("s_min", 1.0), ("i_min", 1.0)):
            if not 0.0 <= config[key] <= hi:
                raise ConfigError(f"params.{key}: {config[key]!r} is outside [0, {hi:g}] (hue in degrees 0-360, "
                                  f"saturation and intensity 0-1)")
        if not 0 <= config["ring_hue"][0] < config["ring_hue"][1] <= 360:
            raise ConfigError(f"params.ring_hue: expected [min, max] with 0 <= min < max <= 360 (deg), got "
                              f"{config['ring_hue']!r}")
        lo, hi = config["working_range_mm"]
        if not 0 < lo < hi:
            raise ConfigError(f"params.working_range_mm: expected [min, max] with 0 < min < max (mm), got "
                              f"{config['working_range_mm']!r}")
        if config["h_min"] >= config["h_max"]:
            raise ConfigError(f"params.h_min: the hue range [{config['h_min']}, {config['h_max']}] is empty; "
                              f"give h_min < h_max")
        return config

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="needle_ar/camera", name="endoscope"),
                         rrb.TextLogView(origin="needle_ar", name="states")),
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="world"),
                         rrb.TimeSeriesView(origin="needle_ar", name="errors and timings"))))

    def run(self, ctx: Any, config: dict) -> Results:
        from surgapp_needle_ar.runner import run
        return run(ctx, config)  # validated once by the session loader (contract v2)
