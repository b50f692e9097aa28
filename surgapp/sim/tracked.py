"""Tracked objects for camera-to-robot calibration (paper 004): a board carrying a tracker marker, and a
holder body carrying a marker (the endoscope's, or anything a camera or tool is mounted on).

Session file (lengths m, angles deg; ``marker_offset`` in m and a rotation vector in rad, or a 4x4)::

    [[sim.bodies]]
    name = "calib_board"; kind = "tracked_board"
    board = {kind = "charuco", cols = 6, rows = 5, square_length_m = 0.01, marker_length_m = 0.007,
             dictionary = "DICT_4X4_50"}
    marker_offset = [[0, 0, -1, 0], [-1, 0, 0, -0.08], [0, 1, 0, 0], [0, 0, 0, 1]]   # g_MdD (paper eq. 2)
    px_per_m = 10000             # texture resolution (whole pixels per square)
    [[sim.bodies]]
    name = "endoscope_holder"; kind = "holder"; size = [0.01, 0.01, 0.04]
    marker_offset = [0.0, -0.04, -0.25, 0.2, 0.1, 0.0]                                 # T_holder_marker

A ``tracked_board`` is a textured target (its body frame is the target frame: centre, x right, y up, z out
of the face) plus two static frames under it: ``<name>_grid`` (the board frame D of ``BoardSpec``:
truth for the corners) and ``<name>_marker`` (the marker Md, at ``marker_offset`` = g_MdD from the grid).
A ``holder`` is a small box (no collision: it must not hide markers from the tracker) with the static
frame ``<name>_marker`` at ``marker_offset``; mount a camera on it (``mount = "<name>"``) and move it with
``set_body_pose`` to stand for the passive joints of the arm that holds it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from surgapp.devices.arm_settings import T_from_param
from surgapp.errors import ConfigError
from surgapp.sim.params import number, vector

BODY_KEYS = {
    "tracked_board": {"board", "marker_offset", "marker_frame", "px_per_m"},
    "holder": {"size", "colour", "marker_offset", "marker_frame"},
}
#: Paper 004 eq. 2: the board's marker-to-grid transform (m).
PAPER_BOARD_OFFSET = ((0.0, 0.0, -1.0, 0.0), (-1.0, 0.0, 0.0, -0.08), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def add_body(world: Any, kind: str, name: str, T: np.ndarray, motions: list, where: str, **kw: Any) -> int:
    """Add a ``tracked_board`` or a ``holder`` from its ``[[sim.bodies]]`` keys."""
    if kind == "tracked_board":
        return _add_board(world, name, T, motions, where, **kw)
    return _add_holder(world, name, T, motions, where, **kw)


def _add_board(world: Any, name: str, T: np.ndarray, motions: list, where: str, *, board: Any = None,
               marker_offset: Any = PAPER_BOARD_OFFSET, marker_frame: Any = None, px_per_m: Any = 10000,
               collision: Any = True) -> int:
    from surgapp.vision.boards import parse_board

    if not isinstance(board, dict):
        raise ConfigError(f"{where}.board: a tracked board needs its board table, e.g. board = {{kind = \"charuco\", "
                          f"cols = 6, rows = 5, square_length_m = 0.01, marker_length_m = 0.007, "
                          f"dictionary = \"DICT_4X4_50\"}}")
    spec = parse_board({"name": name, **board}, f"{where}.board")
    res = number(f"{where}.px_per_m", px_per_m, lo=100)
    try:
        image = spec.render(res)  # with its white quiet zone, symmetric: the centre stays the board's centre
    except ValueError as err:
        raise ConfigError(f"{where}.px_per_m: {err}") from None
    rgb = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image
    size = (image.shape[1] / res, image.shape[0] / res)
    body = world.add_textured_plane(rgb, size, T, name, collision=bool(collision), motion=motions)
    T_Md_D = T_from_param(marker_offset, f"{where}.marker_offset")
    T_target_D = spec.T_centred_board()
    _mount(world, name, f"{name}_grid", T_target_D)
    _mount(world, name, str(marker_frame or f"{name}_marker"), T_target_D @ np.linalg.inv(T_Md_D))
    return body


def _add_holder(world: Any, name: str, T: np.ndarray, motions: list, where: str, *, size: Any = (0.01, 0.01, 0.04),
                colour: Any = (0.2, 0.2, 0.22), marker_offset: Any = (0.0, 0.0, -0.2), marker_frame: Any = None,
                collision: Any = False) -> int:
    ext = vector(f"{where}.size", size, 3, positive=True)
    body = world.add_primitive(name, "box", ext, T, colour=colour, collision=bool(collision), motion=motions,
                               where=where)
    _mount(world, name, str(marker_frame or f"{name}_marker"), T_from_param(marker_offset, f"{where}.marker_offset"))
    return body


def _mount(world: Any, parent: str, child: str, T: np.ndarray) -> None:
    if world.frames is not None:
        world.frames.set(parent, child, T, static=True, source="sim tracked")
