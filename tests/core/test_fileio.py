"""Atomic writes: new files, refusal, explicit overwrite with a backup, folders, no temp files left behind."""

import os
import stat

import pytest

from surgapp.results.fileio import FileExistsRefused, atomic_write_bytes, atomic_write_json, atomic_write_text


def test_new_file_is_written_with_ordinary_permissions(tmp_path):
    p = atomic_write_text(tmp_path / "sub" / "a.txt", "hello")
    assert p.read_text() == "hello"
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~_umask()
    assert sorted(os.listdir(p.parent)) == ["a.txt"]  # no temp file left


def test_existing_file_is_refused_and_kept(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("old")
    with pytest.raises(FileExistsRefused, match="already exists; pass overwrite=True"):
        atomic_write_json(p, {"x": 1})
    assert p.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["a.json"]


def test_overwrite_keeps_the_previous_file_as_backup(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write_bytes(p, b"one")
    atomic_write_bytes(p, b"two", overwrite=True)
    assert p.read_bytes() == b"two" and (tmp_path / "a.bin.bak").read_bytes() == b"one"
    atomic_write_bytes(p, b"three", overwrite=True)
    assert p.read_bytes() == b"three" and (tmp_path / "a.bin.bak").read_bytes() == b"two"
    atomic_write_bytes(p, b"four", overwrite=True, backup=False)
    assert p.read_bytes() == b"four" and (tmp_path / "a.bin.bak").read_bytes() == b"two"


def test_a_folder_is_never_replaced(tmp_path):
    d = tmp_path / "results"
    d.mkdir()
    (d / "keep.txt").write_text("x")
    for overwrite in (False, True):
        with pytest.raises(FileExistsRefused, match="is a folder"):
            atomic_write_text(d, "data", overwrite=overwrite)
    assert (d / "keep.txt").read_text() == "x" and sorted(os.listdir(tmp_path)) == ["results"]


def test_numpy_values_become_json(tmp_path):
    np = pytest.importorskip("numpy")
    p = atomic_write_json(tmp_path / "r.json", {"a": np.arange(3), "b": np.float32(0.5)})
    assert p.read_text() == '{\n  "a": [\n    0,\n    1,\n    2\n  ],\n  "b": 0.5\n}\n'


def test_undefined_values_are_written_as_strict_json_null(tmp_path):
    import json

    np = pytest.importorskip("numpy")
    p = atomic_write_json(tmp_path / "r.json", {"R": float("nan"), "rows": [{"e": np.float64(np.inf)}, 1.5],
                                                "arr": np.array([1.0, np.nan])})
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    strict = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON token {c}"))
    assert strict == {"R": None, "rows": [{"e": None}, 1.5], "arr": [1.0, None]}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
