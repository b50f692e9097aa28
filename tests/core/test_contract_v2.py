"""Plugin contract v2: typed list params, ctx.frames_of, VisualSink.replace, Status, log_series, results toolkit."""

import csv
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.rrd import read_rrd  # noqa: E402

from surgapp.errors import Cancelled, ConfigError, EndOfStream  # noqa: E402
from surgapp.plugin import Param, Plugin  # noqa: E402
from surgapp.plugin.context import RunContext  # noqa: E402
from surgapp.plugin.visuals import Mesh, Status, Text, VisualSink  # noqa: E402
from surgapp.recording import Recorder  # noqa: E402
from surgapp.results import stats, tables  # noqa: E402
from surgapp.results.fileio import FileExistsRefused, atomic_write_json  # noqa: E402
from surgapp.results.figures import savefig_atomic  # noqa: E402


# ---- typed list parameters -------------------------------------------------------------------------------
def test_list_param_converts_and_checks_each_element():
    p = Param("xs", list, [], item=float, min_len=2, max_len=3, min=0.0)
    assert p.validate([1, 2.5]) == [1.0, 2.5] and all(isinstance(v, float) for v in p.validate([1, 2]))
    for bad, words in (([1], "at least 2 elements, got 1"), ([1, 2, 3, 4], "at most 3 elements, got 4"),
                       ([1, "a"], "params.xs[1]: expected a number, got 'a'"), ([1, True], "params.xs[1]"),
                       ([1, -0.5], "params.xs[1]: -0.5 is below the minimum 0.0"), ([1, float("nan")], "nan"),
                       ("1,2", "params.xs: expected a list")):
        with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
            p.validate(bad)


def test_list_param_choices_per_element_and_tables_as_items():
    p = Param("configs", list, ["a"], item=str, choices=("a", "b"))
    assert p.validate(["b", "a"]) == ["b", "a"]
    with pytest.raises(ConfigError, match=r"params.configs\[1\]: 'c' is not one of 'a', 'b'"):
        p.validate(["a", "c"])
    boards = Param("boards", list, [], item=dict)
    with pytest.raises(ConfigError, match=r"params.boards\[0\]: expected a table"):
        boards.validate([3])
    with pytest.raises(TypeError, match="for list parameters"):
        Param("n", int, 1, item=int)


def test_defaults_are_copies_so_a_run_cannot_change_the_next_ones():
    class P(Plugin):
        name = "p"
        params = (Param("xs", list, [1.0], item=float),)

        def run(self, ctx, config):
            return {}

    first = P().validate({})
    first["xs"].append(2.0)
    assert P().validate({}) == {"xs": [1.0]}


# ---- ctx.frames_of ------------------------------------------------------------------------------------------
class _Camera:
    def __init__(self, n):
        self.n, self.i = n, 0

    def grab(self):
        if self.i >= self.n:
            raise EndOfStream(f"recording ended after {self.n} frames")
        self.i += 1
        return self.i - 1


class _Progress:
    def __init__(self):
        self.totals, self.advanced = [], 0

    def total(self, n):
        self.totals.append(n)

    def advance(self, k=1):
        self.advanced += k

    def message(self, text):
        pass


def _ctx(camera, progress, cancel=lambda: False):
    return RunContext(frames=None, devices={"camera": camera}, recorder=None, artifacts=Path("."), seed=0,
                      rng=np.random.default_rng(0), log=logging.getLogger("t"), progress=progress,
                      cancel_check=cancel)


def test_frames_of_stops_at_max_frames_or_the_end_of_the_stream():
    progress = _Progress()
    assert list(_ctx(_Camera(10), progress).frames_of("camera", 4)) == [0, 1, 2, 3]
    assert progress.totals == [4] and progress.advanced == 4
    progress = _Progress()
    assert list(_ctx(_Camera(3), progress).frames_of("camera", max_frames=0)) == [0, 1, 2]
    assert progress.totals == [] and progress.advanced == 3
    with pytest.raises(ConfigError, match=r"\[devices.tracker\]"):
        next(_ctx(_Camera(3), progress).frames_of("tracker"))


def test_frames_of_checks_cancellation_before_every_grab():
    camera, progress = _Camera(10), _Progress()
    seen = []
    with pytest.raises(Cancelled):
        for frame in _ctx(camera, progress, cancel=lambda: len(seen) >= 2).frames_of():
            seen.append(frame)
    assert seen == [0, 1] and camera.i == 2  # no frame grabbed after the stop


# ---- visuals -----------------------------------------------------------------------------------------------
def test_replace_removes_what_is_gone_under_the_prefix_only_and_notifies_once():
    sink = VisualSink()
    sink.put(Text("other/a", "kept"), Text("m/1", "x"), Text("m/2", "y"))
    scenes = []
    sink.subscribe(scenes.append)
    sink.replace("m/", [Text("m/2", "y2"), Text("m/3", "z")])
    assert sorted(sink.snapshot().items) == ["m/2", "m/3", "other/a"]
    assert sink.snapshot().items["m/2"].text == "y2" and len(scenes) == 1
    sink.replace("m/", [])
    assert sorted(sink.snapshot().items) == ["other/a"]
    with pytest.raises(ValueError, match="not under the prefix"):
        sink.replace("m/", [Text("q", "no")])


def test_status_holds_typed_fields_and_is_ignored_by_the_3d_renderers():
    s = Status("glenoid/status", "navigation", {"R": 0.93, "threshold": 0.9, "reached": False, "state": "go"},
               level="warn")
    assert s.fields["R"] == 0.93 and s.fields["reached"] is False and hash(s) == hash(
        Status("glenoid/status", "navigation", dict(s.fields), level="warn"))
    with pytest.raises(ValueError, match="level 'bad'"):
        Status("k", level="bad")
    with pytest.raises(ValueError, match="field 'xs'"):
        Status("k", fields={"xs": [1, 2]})
    assert not hasattr(s, "frame")  # the recording mirror and the VTK scene draw only items with a frame


def test_status_is_not_mirrored_into_the_recording(tmp_path):
    sink = VisualSink()
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror_visuals(sink)
    sink.put(Status("s", "t", {"n": 1}), Mesh("m", "world", primitive="sphere"))
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    assert any(e.endswith("visuals/m") for e in rows) and not any(e.endswith("visuals/s") for e in rows)


# ---- Recorder.log_series ------------------------------------------------------------------------------------
def test_log_series_sends_each_column_on_its_timeline(tmp_path):
    rec = Recorder(tmp_path / "r.rrd")
    t = np.array([0.0, 0.5, 1.25])
    rec.log_series("stats", "time", t, error_px=[1.0, 2.0, np.nan], n=[3, 4, 5])
    rec.log_series("stats/by_frame", "frame", [2, 4, 6], rms=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="column 'bad' has shape"):
        rec.log_series("x", "time", t, bad=[1.0])
    with pytest.raises(ValueError, match="must be integers"):
        rec.log_series("x", "frame", [0.5, 1.0], a=[1, 2])
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    err = rows["/stats/error_px"]
    assert [r["time"] for r in err] == pytest.approx([0.0, 0.5, 1.25])
    assert [r["Scalars:scalars"][0] for r in err[:2]] == [1.0, 2.0] and math.isnan(err[2]["Scalars:scalars"][0])
    assert [r["Scalars:scalars"][0] for r in rows["/stats/n"]] == [3.0, 4.0, 5.0]
    assert [r["frame"] for r in rows["/stats/by_frame/rms"]] == [2, 4, 6]


# ---- results toolkit ----------------------------------------------------------------------------------------
def test_write_table_writes_csv_and_markdown_with_undefined_values(tmp_path):
    rows = [{"config": "SIFT|EPnP", "err": 1.23456, "n": 3}, {"config": "KAZE", "err": math.nan, "extra": None}]
    csv_path, md_path = tables.write_table(rows, tmp_path / "t1")
    assert (csv_path.name, md_path.name) == ("t1.csv", "t1.md")
    with csv_path.open() as fh:
        back = list(csv.DictReader(fh))
    assert back == [{"config": "SIFT|EPnP", "err": "1.23456", "n": "3", "extra": ""},
                    {"config": "KAZE", "err": "", "n": "", "extra": ""}]
    assert md_path.read_text().splitlines() == ["| config | err | n | extra |", "|---|---|---|---|",
                                                "| SIFT\\|EPnP | 1.23 | 3 | — |", "| KAZE | — | — | — |"]
    with pytest.raises(FileExistsRefused):
        tables.write_table(rows, tmp_path / "t1")
    assert tables.markdown_table(rows, [("err", "E (px)")], nd=1) == "| E (px) |\n|---|\n| 1.2 |\n| — |\n"


def test_json_writes_nan_and_infinities_as_null(tmp_path):
    path = atomic_write_json(tmp_path / "r.json", {"a": math.nan, "b": [np.float64(np.inf), 1.5], "c": np.int64(2)})
    assert json.loads(path.read_text()) == {"a": None, "b": [None, 1.5], "c": 2}


def test_describe_against_numpy_and_with_undefined_samples():
    rng = np.random.default_rng(4)
    x = rng.normal(3.0, 2.0, 101)
    d = stats.describe(np.append(x, [np.nan, np.inf]))
    assert d["n"] == 101 and d["mean"] == pytest.approx(x.mean()) and d["std"] == pytest.approx(np.std(x, ddof=1))
    assert d["median"] == pytest.approx(np.median(x)) and d["p90"] == pytest.approx(np.percentile(x, 90))
    assert (d["min"], d["max"]) == (x.min(), x.max())
    empty = stats.describe([np.nan])
    assert empty["n"] == 0 and math.isnan(empty["mean"])
    assert math.isnan(stats.describe([2.0])["std"])
    assert stats.quantiles([1, 2, 3, 4, 5], [0.0, 0.5, 1.0]) == [1.0, 3.0, 5.0]


def test_savefig_atomic_writes_a_png_and_refuses_to_overwrite(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = savefig_atomic(fig, tmp_path / "f.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not plt.get_fignums()
    fig2, _ = plt.subplots()
    with pytest.raises(FileExistsRefused):
        savefig_atomic(fig2, tmp_path / "f.png")
