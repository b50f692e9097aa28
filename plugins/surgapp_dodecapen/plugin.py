"""The dodecapen plugin (paper 002): a dodecahedron-marker pen tracked by one camera steers a virtual
laparoscopic instrument about a fixed incision, drawn over the surgical video of a second camera (``scope``).

The module stays light (stdlib and surgapp.plugin only); ``run`` imports the method (``procedure``).
"""

from __future__ import annotations

from typing import Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results

DICTIONARIES = tuple(f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)) + ("DICT_ARUCO_ORIGINAL",)
REFINEMENTS = ("edges", "subpix", "contour", "none")


class DodecapenPlugin(Plugin):
    name = "dodecapen"
    title = "DodecaPen virtual instrument"
    description = ("Tracks a dodecahedron pen with ArUco markers on its faces from one camera (object calibration, "
                   "pivot calibration, tracking with per-pose uncertainty, Kalman filter) and steers a virtual "
                   "laparoscopic tool about a fixed incision over the scope video; streams it over OpenIGTLink.")
    params = (
        Param("dictionary", str, "DICT_4X4_50", "ArUco dictionary of the pen's markers", choices=DICTIONARIES),
        Param("marker_size_m", float, 0.020, "printed marker side", min=1e-3, max=0.2, unit="m"),
        Param("edge_m", float, 0.022, "dodecahedron edge (the nominal model)", min=5e-3, max=0.2, unit="m"),
        Param("ids", list, list(range(11)), "marker ids on faces 0..10 (the nominal model)", item=int, min=0,
              min_len=2, max_len=11),
        Param("pen_length_m", float, 0.12, "tip distance beyond the pen face (the nominal model)", min=0.0, unit="m"),
        Param("model", str, "calibrate", "pen model: calibrate (object calibration from a turning video first), "
              "nominal (the design), or a model file path (JSON)"),
        Param("save_model", str, "", "also write the calibrated model to this path (refused if it exists)"),
        Param("calibration_frames", int, 90, "frames of the object-calibration video", min=10),
        Param("reference_marker", int, -1, "object calibration's reference marker (-1: the one seen most)", min=-1),
        Param("pivot", bool, True, "pivot-calibrate the tip (turn the pen about its tip) before tracking"),
        Param("pivot_frames", int, 45, "frames of the pivot-calibration video", min=5),
        Param("distances_m", list, [0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50],
              "simulation protocol: trial distances", item=float, min=0.05, max=3.0),
        Param("captures", int, 5, "simulation protocol: captures per distance", min=1),
        Param("frames_per_capture", int, 12, "simulation protocol: frames per capture", min=2),
        Param("dropout_frames", int, 3, "simulation protocol: the pen is hidden for this many frames once per "
              "capture (the filter's prediction is tested on it; 0: never)", min=0),
        Param("max_frames", int, 0, "live tracking: stop after this many frames (0: until the stream ends)", min=0),
        Param("roi", bool, True, "search near the previous projection (full-frame fallback)"),
        Param("refine", str, "edges", "corner refinement", choices=REFINEMENTS),
        Param("max_oblique_deg", float, 65.0, "drop markers seen more edge-on than this (others remaining)",
              min=10.0, max=90.0, unit="deg"),
        Param("max_predict_s", float, 0.3, "the filter predicts through dropouts this long, then the pen is lost",
              min=0.0, unit="s"),
        Param("incision", list, [0.0, 0.0, 0.0], "incision point in incision_frame", item=float, min_len=3,
              max_len=3, unit="m"),
        Param("incision_frame", str, "world", "registry frame of the incision point (tracked or fixed)"),
        Param("tool_offset", list, [0.0, 0.0, -0.08], "tooltip home relative to the incision", item=float,
              min_len=3, max_len=3, unit="m"),
        Param("tool_scale", float, 1.0, "pen motion -> tool motion scale", min=0.01, max=100.0),
        Param("shaft_length_m", float, 0.30, "instrument shaft length", min=0.01, unit="m"),
        Param("roll_opens_jaws_deg", float, 0.0, "open the jaws when the pen rolls beyond this (0: key only)",
              min=0.0, max=180.0, unit="deg"),
        Param("scope_every", int, 3, "overlay the tool on every n-th scope frame", min=1),
        Param("igtl_port", int, 0, "stream the instrument pose over OpenIGTLink on this port (0: off)", min=0,
              max=65535),
        Param("record_every", int, 1, "log every n-th annotated pen-camera image", min=1),
        Param("pen_body", str, "pen", "simulation: the pen body whose truth evaluation uses"),
    )
    devices = (DeviceRole("camera", "camera", help="the camera that sees the pen (calibrated with camera_calib)"),
               DeviceRole("scope", "camera", optional=True, help="the surgical-field video the tool is drawn over"))
    panel = "surgapp_dodecapen.panel:create"

    def validate(self, params: Any) -> dict:
        config = super().validate(params)
        if len(set(config["ids"])) != len(config["ids"]):
            raise ConfigError(f"params.ids: marker ids must be distinct, got {config['ids']!r}")
        if config["marker_size_m"] >= config["edge_m"] * 1.2:
            raise ConfigError(f"params.marker_size_m: a {config['marker_size_m'] * 1000:g} mm marker does not fit a "
                              f"face of a {config['edge_m'] * 1000:g} mm dodecahedron")
        if not config["model"].strip():
            raise ConfigError("params.model: give calibrate, nominal or a model file path")
        return config

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="dodecapen/camera", name="pen camera"),
                         rrb.Spatial2DView(origin="dodecapen/scope", name="scope overlay")),
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="3D"),
                         rrb.TimeSeriesView(origin="dodecapen/stats", name="timings and errors"))))

    def run(self, ctx: Any, config: dict) -> Results:
        """Runs the procedure on ``config`` as the session loader validated it (contract v2: validated once)."""
        from surgapp_dodecapen.procedure import Procedure
        return Procedure(ctx, config).run()
