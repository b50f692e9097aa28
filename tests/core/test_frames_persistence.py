"""Saving and loading static edges: round trip, metadata, no silent overwrite, .bak, malformed files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.results.fileio import FileExistsRefused
from surgapp.frames import FrameError, FrameFileError, FrameRegistry


@pytest.fixture
def calib():
    rng = np.random.default_rng(42)
    reg = FrameRegistry(clock=lambda: 50.0)
    Ts = {("world", "base"): g.make_T(Rotation.random(random_state=rng), rng.normal(size=3)),
          ("ee", "cam"): g.make_T(Rotation.random(random_state=rng), rng.normal(size=3) * 0.01)}
    reg.set("world", "base", Ts[("world", "base")], static=True, source="dvrk_calib",
            meta={"rms_mm": 0.16, "method": "rcm-fit", "n_samples": 100})
    reg.set("base", "ee", np.eye(4))                                  # dynamic: not saved
    reg.set("ee", "cam", Ts[("ee", "cam")], static=True, source="handeye", meta={"residual": np.float64(0.5)})
    return reg, Ts


def test_round_trip_is_exact_and_keeps_metadata(tmp_path, calib):
    reg, Ts = calib
    path = reg.save(tmp_path / "calib.json", note="OR 3, before the case")
    doc = json.loads(path.read_text())
    assert doc["note"] == "OR 3, before the case" and doc["format"] == "surgapp-frames"
    assert [(e["parent"], e["child"]) for e in doc["edges"]] == [("world", "base"), ("ee", "cam")]
    loaded = FrameRegistry.load(path, clock=lambda: 7.0)
    for (p, c), T in Ts.items():
        np.testing.assert_array_equal(loaded.lookup(p, c), T)          # JSON floats round-trip exactly
    infos = {(e.parent, e.child): e for e in loaded.edges()}
    assert set(infos) == set(Ts) and all(e.static for e in infos.values())
    wb = infos[("world", "base")]
    assert wb.source == "dvrk_calib" and dict(wb.meta) == {"rms_mm": 0.16, "method": "rcm-fit", "n_samples": 100}
    assert infos[("ee", "cam")].meta["residual"] == 0.5
    assert "created_utc" in doc["edges"][0] and doc["saved_utc"].endswith("+00:00")


def test_file_is_readable_one_row_per_line(tmp_path, calib):
    reg, Ts = calib
    text = reg.save(tmp_path / "c.json").read_text()
    assert text.count('"T": [') == 2
    row = json.dumps(Ts[("world", "base")][0].tolist()).replace(",", ", ").replace(",  ", ", ")
    assert row in text


def test_never_overwrites_silently_and_keeps_backup(tmp_path, calib):
    reg, Ts = calib
    path = tmp_path / "calib.json"
    reg.save(path, note="first")
    with pytest.raises(FileExistsRefused, match="overwrite=True"):
        reg.save(path, note="second")
    assert json.loads(path.read_text())["note"] == "first"
    reg.save(path, overwrite=True, note="second")
    assert json.loads(path.read_text())["note"] == "second"
    assert json.loads((tmp_path / "calib.json.bak").read_text())["note"] == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib.json", "calib.json.bak"]   # no temp left


def test_load_into_existing_registry(tmp_path, calib):
    reg, Ts = calib
    path = reg.save(tmp_path / "c.json")
    live = FrameRegistry()
    live.set("base", "ee", g.make_T(t=[0, 0, 0.1]))
    live.load_static(path)
    expected = Ts[("world", "base")] @ g.make_T(t=[0, 0, 0.1]) @ Ts[("ee", "cam")]
    np.testing.assert_allclose(live.lookup("world", "cam"), expected, atol=1e-12)
    with pytest.raises(FrameFileError, match="already in the registry.*replace=True"):
        live.load_static(path)
    live.load_static(path, replace=True)
    # a conflicting tree is refused as a whole, naming the file
    other = FrameRegistry()
    other.set("x", "cam", np.eye(4))
    with pytest.raises(FrameFileError, match=r"c\.json.*second parent"):
        other.load_static(path)
    assert [(e.parent, e.child) for e in other.edges()] == [("x", "cam")]


def _write(tmp_path, content, name="bad.json"):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


def _good_doc():
    return {"format": "surgapp-frames", "version": 1,
            "edges": [{"parent": "a", "child": "b", "T": np.eye(4).tolist()}]}


@pytest.mark.parametrize("content, problem", [
    ("", "empty"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "not UTF-8"),
    ("{\"format\": \"surgapp-frames\",\n  \"version\": 1,,}", "line 2, column"),
    ("[1, 2, 3]", "not a surgapp frames file"),
    (json.dumps({"format": "other"}), "not a surgapp frames file"),
    (json.dumps({**_good_doc(), "version": 99}), "newer surgapp"),
    (json.dumps({**_good_doc(), "edges": {}}), "must be a list"),
    (json.dumps({**_good_doc(), "edges": [{"parent": "a", "T": np.eye(4).tolist()}]}), "edges\\[0\\] lacks 'child'"),
    (json.dumps({**_good_doc(), "edges": [{"parent": "a", "child": "b", "T": [[1, 0], [0, 1]]}]}), "a -> b.*4x4"),
    (json.dumps({**_good_doc(), "edges": [{"parent": "a", "child": "b",
                                             "T": np.diag([2.0, 2, 2, 1]).tolist()}]}), "orthonormal"),
    (json.dumps({**_good_doc(), "edges": [{"parent": "a", "child": "b", "T": np.eye(4).tolist()},
                                            {"parent": "b", "child": "a", "T": np.eye(4).tolist()}]}), "loop"),
    (json.dumps({**_good_doc(), "edges": [{"parent": "a", "child": "b", "T": np.eye(4).tolist(),
                                             "meta": [1]}]}), "meta"),
])
def test_malformed_files_give_clear_errors(tmp_path, content, problem):
    path = _write(tmp_path, content)
    with pytest.raises(FrameFileError, match=problem) as e:
        FrameRegistry.load(path)
    assert str(path) in str(e.value)
    assert isinstance(e.value, FrameError)


def test_missing_file(tmp_path):
    with pytest.raises(FrameFileError, match="no such file"):
        FrameRegistry.load(tmp_path / "nope.json")


def test_unserialisable_meta_is_a_clear_error(tmp_path):
    reg = FrameRegistry()
    reg.set("a", "b", np.eye(4), static=True, meta={"fn": object()})
    with pytest.raises(FrameError, match="meta is not JSON"):
        reg.save(tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("text, message", [
    ('{"format": ' * 200_000 + '1' + '}' * 200_000, "nested too deeply"),
    ('[' * 200_000 + ']' * 200_000, "nested too deeply"),
    ('{"format": NaN}', "NaN is not a JSON number"),
])
def test_hostile_frames_files_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "calib.json"
    path.write_text(text)
    with pytest.raises(FrameFileError, match=message):
        FrameRegistry.load(path)


def test_nan_in_saved_meta_is_written_as_null(tmp_path):
    reg = FrameRegistry()
    reg.set("world", "camera", np.eye(4), static=True, meta={"rms_px": float("nan"), "ok": 1.5})
    path = reg.save(tmp_path / "calib.json")
    doc = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c} in the file"))
    assert doc["edges"][0]["meta"] == {"rms_px": None, "ok": 1.5}
    assert FrameRegistry.load(path).lookup("world", "camera").shape == (4, 4)
