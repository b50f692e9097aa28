"""The plane cut, visibility filter and distances on meshes whose answers are known in closed form."""

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.render.mesh_cut import MeshCutter, load_mesh, polydata_from_arrays, polylines
from surgapp.sim import meshes
from surgapp.sim.needle import height_field_mesh


def _flat(n=11, size=0.1):
    return height_field_mesh(np.zeros((n, n)), (size, size))


def test_cut_of_a_flat_sheet_is_the_line_of_the_plane():
    V, _, _, F = _flat()
    cutter = MeshCutter(polydata_from_arrays(V, F))
    segs = cutter.cut(np.array([0.013, 0.0, 0.0]), np.array([1.0, 0.0, 0.3]))  # meets z = 0 on x = 0.013
    assert len(segs) > 0
    pts = segs.reshape(-1, 3)
    assert np.allclose(pts[:, 0], 0.013, atol=1e-9) and np.allclose(pts[:, 2], 0.0, atol=1e-12)
    assert pts[:, 1].min() == pytest.approx(-0.05) and pts[:, 1].max() == pytest.approx(0.05)
    lines = polylines(segs)
    assert len(lines) == 1 and np.ptp(lines[0][:, 1]) == pytest.approx(0.1)


def test_visibility_hides_lines_behind_a_face_and_distance():
    V, _, _, F = _flat()
    box_V, _, _, box_F = meshes.box((0.02, 0.2, 0.002))
    box_V = box_V + [0.0, 0.0, 0.02]  # a slab 2 cm above the sheet, over x in [-0.01, 0.01]
    V2 = np.vstack([V, box_V])
    F2 = np.vstack([F, box_F + len(V)])
    cutter = MeshCutter(polydata_from_arrays(V2, F2))
    eye = np.array([0.0, 0.0, 0.1])
    segs = np.array([[[0.0, -0.01, 0.0], [0.0, 0.01, 0.0]],      # straight under the slab: hidden
                     [[0.04, -0.01, 0.0], [0.04, 0.01, 0.0]]])   # beside it: seen
    assert cutter.visible(segs, eye).tolist() == [False, True]
    d = cutter.distance(np.array([[0.03, 0.0, 0.005], [0.03, 0.0, -0.002]]))
    assert d == pytest.approx([0.005, 0.002], abs=1e-9)


def test_bad_mesh_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_mesh(tmp_path / "none.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not an obj\n")
    with pytest.raises(ConfigError, match="bad.obj"):
        load_mesh(bad)
    with pytest.raises(ConfigError, match="unsupported"):
        load_mesh(tmp_path.joinpath("x.txt").write_text("v 0 0 0") and tmp_path / "x.txt")
