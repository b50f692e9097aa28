"""Frame records: CSV round trip (NaN kept), atomic no-overwrite, bad files, column arrays."""

import math

import numpy as np
import pytest

from surgapp.errors import ConfigError, SurgappError
from surgapp_glenoid.records import COLUMNS, FrameRecord, read_csv, to_arrays, write_csv


def _records():
    return [FrameRecord("A", "SIFT-EPnP", 0, 1, 2, 3, True, True, 120.0, 21.5, 0.3125, 1.25, 2.0, True, 1, 0.75),
            FrameRecord("A", "SIFT-EPnP", 0, 1, 2, 4, True, False, math.nan, math.nan, math.nan, math.nan,
                        math.nan, False),
            FrameRecord("E, hard", "KAZE-SQPnP", 5, 6, 6, 19, False, False, math.nan, math.nan, math.nan,
                        math.nan, math.nan, False, -1, math.nan, True)]


def _same(a: FrameRecord, b: FrameRecord) -> bool:
    for name in COLUMNS:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


def test_round_trip(tmp_path):
    recs = _records()
    path = write_csv(tmp_path / "frames.csv", recs)
    back = read_csv(path)
    assert len(back) == 3 and all(_same(a, b) for a, b in zip(recs, back))
    with pytest.raises(SurgappError, match="already exists"):
        write_csv(path, recs)
    write_csv(path, recs[:1], overwrite=True)
    assert len(read_csv(path)) == 1


def test_arrays_have_numeric_dtypes():
    arr = to_arrays(_records())
    assert set(arr) == set(COLUMNS)
    assert arr["ok"].dtype == bool and arr["layer"].dtype == np.int64 and arr["f1"].dtype == np.float64
    assert np.isnan(arr["f1"][1]) and arr["dataset"][2] == "E, hard" and arr["in_training"][2]
    empty = to_arrays([])
    assert empty["f1"].shape == (0,) and empty["ok"].dtype == bool


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        read_csv(tmp_path / "none.csv")
    (tmp_path / "h.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match="not a frame-record CSV"):
        read_csv(tmp_path / "h.csv")
    path = write_csv(tmp_path / "v.csv", _records()[:1])
    path.write_text(path.read_text().replace(",120.0,", ",lots,"))
    with pytest.raises(ConfigError, match=r"v.csv:2: column 'f1'"):
        read_csv(path)


def test_numpy_scalars_are_stored_as_python_values(tmp_path):
    r = FrameRecord("A", "SIFT-EPnP", np.int64(1), 2, 3, 4, np.bool_(True), np.bool_(True), np.float64(10.0),
                    np.float32(2.5), 0.5, 1.0, 2.0, np.bool_(True), np.int64(1), np.float64(0.25))
    assert type(r.layer) is int and type(r.ok) is bool and type(r.f1) is float and type(r.decision) is float
    back, = read_csv(write_csv(tmp_path / "np.csv", [r]))
    assert _same(r, back)
