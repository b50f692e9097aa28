"""The pen model: the designed dodecahedron's geometry (closed form) and the model file's validation."""

import json

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.results.fileio import FileExistsRefused
from surgapp.sim.pen import dodecahedron_layout
from surgapp_dodecapen.pen_model import load_model, nominal_model, save_model


def test_dodecahedron_closed_form():
    a = 0.022
    layout = dodecahedron_layout(a)
    inradius = a / 2 * np.sqrt(5 / 2 + 11 / 10 * np.sqrt(5))
    assert np.allclose(np.linalg.norm(layout.centres, axis=1), inradius, atol=1e-12)
    edges = np.linalg.norm(layout.face_vertices - np.roll(layout.face_vertices, -1, axis=1), axis=2)
    assert np.allclose(edges, a, atol=1e-12)
    cos = layout.normals @ layout.normals.T
    neighbours = np.isclose(cos, 1 / np.sqrt(5), atol=1e-9)  # dihedral angle 116.57 deg
    assert (neighbours.sum(axis=1) == 5).all()
    assert np.allclose(layout.normals[11], [0, 0, -1]) and np.allclose(layout.normals[0], [0, 0, 1])


def test_nominal_markers_sit_on_their_faces_inside_the_pentagon():
    model = nominal_model()
    layout = dodecahedron_layout(0.022)
    assert len(model.ids) == 11
    for k in range(11):
        c = model.corners[k]
        assert np.allclose((c - layout.centres[k]) @ layout.normals[k], 0, atol=1e-12)
        assert np.allclose(model.normals()[k], layout.normals[k])
        # every corner inside the pentagon (at least 0.5 mm from its edges)
        assert np.all(np.linalg.norm(c - layout.centres[k], axis=1) < 0.0151 - 0.0005)


def test_model_file_round_trip_and_no_silent_overwrite(tmp_path):
    model = nominal_model()
    path = save_model(tmp_path / "pen.json", model)
    back = load_model(path)
    assert back.ids == model.ids and np.allclose(back.corners, model.corners) and np.allclose(back.tip, model.tip)
    with pytest.raises(FileExistsRefused):
        save_model(path, model)


def _write(tmp_path, d):
    p = tmp_path / "bad.json"
    p.write_text(d if isinstance(d, str) else json.dumps(d))
    return p


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(markers=d["markers"][:1]), "at least 2 markers"),
    (lambda d: d["markers"][0].update(id=77), "not in DICT_4X4_50"),
    (lambda d: d["markers"][1].update(id=d["markers"][0]["id"]), "more than once"),
    (lambda d: d["markers"][0].update(corners=[[0, 0, 0]] * 3), "4 corners"),
    (lambda d: d["markers"][0].update(corners=(np.array(d["markers"][0]["corners"]) * 1000).tolist()), "sides"),
    (lambda d: d.update(format="something else"), "not a pen model"),
])
def test_bad_model_files_are_refused_naming_the_problem(tmp_path, mutate, message):
    d = nominal_model().to_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=message):
        load_model(_write(tmp_path, d))


def test_malformed_and_missing_files(tmp_path):
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_model(_write(tmp_path, "{not json"))
    with pytest.raises(ConfigError, match="not found"):
        load_model(tmp_path / "absent.json")
