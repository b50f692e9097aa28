"""``surgapp target dodecapen``: the pen's 11 marker faces at exact scale, to cut out and glue on a printed
dodecahedron (paper 002, III-A).

Each face is its pentagon (the cut line, edge ``--edge-mm``) with its marker centred and turned as the
nominal model expects, numbered "face k / id m" beside it; the core adds the 100 mm check ruler and writes
PDF/PNG/SVG (``surgapp.vision.targets``).  Registered under the entry-point group ``surgapp.targets``.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.vision.targets import PX_PER_MM, Sheet, TargetKind, register_target_kind

COLS = 4
GAP_MM = 4.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--edge-mm", type=float, default=22.0, help="dodecahedron edge (default 22)")
    p.add_argument("--marker-mm", type=float, default=20.0, help="marker side (default 20)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--ids", default="0,1,2,3,4,5,6,7,8,9,10", help="marker ids of faces 0..10, comma-separated")


def build(args: argparse.Namespace) -> Sheet:
    from surgapp.sim.pen import dodecahedron_layout, parse_pen
    try:
        ids = [int(v) for v in str(args.ids).split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--ids: expected comma-separated integers, got {args.ids!r}") from None
    cfg = parse_pen({"edge": args.edge_mm / 1000, "marker_size": args.marker_mm / 1000,
                     "dictionary": args.dictionary, "ids": ids}, "target dodecapen")
    layout = dodecahedron_layout(cfg["edge"])
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg["dictionary"]))
    R_f = args.edge_mm / (2 * np.sin(np.radians(36)))  # pentagon circumradius, mm
    tile = 2 * R_f + GAP_MM + 6.0  # room for the label
    rows = -(-len(ids) // COLS)
    W, H = round(COLS * tile * PX_PER_MM), round(rows * tile * PX_PER_MM)
    img = np.full((H, W), 255, np.uint8)
    marker_px = round(args.marker_mm * PX_PER_MM)
    for k, m in enumerate(ids):
        cx, cy = ((k % COLS) + 0.5) * tile * PX_PER_MM, ((k // COLS) + 0.5) * tile * PX_PER_MM
        T = np.linalg.inv(layout.T_body_face[k])
        pent = (T[:3, :3] @ layout.face_vertices[k].T).T + T[:3, 3]  # pentagon in the face frame, m
        # face frame (x right, y up; m) -> page pixels (x right, y down)
        px = np.column_stack([cx + pent[:, 0] * 1000 * PX_PER_MM, cy - pent[:, 1] * 1000 * PX_PER_MM])
        cv2.polylines(img, [np.round(px * 16).astype(np.int32)], True, 150, 2, cv2.LINE_AA, 4)
        marker = cv2.aruco.generateImageMarker(d, m, marker_px)
        x0, y0 = round(cx - marker_px / 2), round(cy - marker_px / 2)
        img[y0:y0 + marker_px, x0:x0 + marker_px] = marker
        cv2.putText(img, f"face {k} / id {m}", (round(cx - R_f * PX_PER_MM), round(cy + (R_f + 4) * PX_PER_MM)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.09 * PX_PER_MM, 0, max(1, PX_PER_MM // 5), cv2.LINE_AA)
    spec = (f'[[sim.bodies]] kind = "pen", edge = {args.edge_mm / 1000:g}, marker_size = {args.marker_mm / 1000:g}, '
            f'dictionary = "{cfg["dictionary"]}", ids = {ids}')
    return Sheet(img, W / PX_PER_MM, H / PX_PER_MM, spec,
                 f"DodecaPen faces: {args.marker_mm:g} mm {cfg['dictionary']} markers, {args.edge_mm:g} mm edges "
                 "(cut along the grey lines)",
                 "--edge-mm", args.edge_mm)


register_target_kind(TargetKind("dodecapen", "the DodecaPen's 11 marker faces (pentagons with markers)",
                                add_arguments, build))
