"""Session files: resolution, --set overrides, and one clear ConfigError for every kind of bad input."""

import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.distinfo import make_dist  # noqa: E402
from surgapp_testplugin.plugin import ProbePlugin  # noqa: E402
from surgapp_testplugin.testing import _fake_camera_backend  # noqa: E402,F401 (autouse fixture)
from surgapp_testplugin.sessions import VALID, write_session  # noqa: E402

from surgapp import cli  # noqa: E402
from surgapp.plugin.discovery import Catalog  # noqa: E402
from surgapp.errors import ConfigError  # noqa: E402
from surgapp.session import load_session, parse_override  # noqa: E402

CATALOG = Catalog.of(ProbePlugin)



def load(path, overrides=()):
    return load_session(path, overrides, catalog=CATALOG)


def test_valid_session_resolves_defaults_and_types(tmp_path):
    path = write_session(tmp_path / "sessions")
    cfg = load(path)
    assert (cfg.name, cfg.plugin, cfg.seed, cfg.description) == ("probe-test", "probe", 3, "a probe run")
    assert cfg.devices == {"camera": {"backend": "test-fake", "width": 64}}
    assert cfg.params["frames"] == 4 and cfg.params["gain"] == 3.0
    assert cfg.params["detector"] == "orb" and cfg.params["step"] == 0.01  # defaults filled in
    assert cfg.sim is None and cfg.path == path


def test_name_resolves_in_cwd_sessions(tmp_path, monkeypatch):
    write_session(tmp_path / "sessions")
    monkeypatch.chdir(tmp_path)
    assert load("probe-test").path.resolve() == (tmp_path / "sessions" / "probe-test.toml").resolve()
    with pytest.raises(ConfigError, match=r"no session named 'probe-tst'.*did you mean 'probe-test'"):
        load("probe-tst")
    assert load("probe-test.toml").path.resolve() == (tmp_path / "sessions" / "probe-test.toml").resolve()
    with pytest.raises(ConfigError, match=r"probe-tst.toml: no such session file"):
        load("probe-tst.toml")


@pytest.mark.parametrize("item, expected", [
    ("seed=7", (("seed",), 7)),
    ('params.detector="kaze"', (("params", "detector"), "kaze")),
    ("params.detector=kaze", (("params", "detector"), "kaze")),  # what the shell leaves of "kaze"
    ('devices.camera.backend="opencv"', (("devices", "camera", "backend"), "opencv")),
    ("params.camera_xyz=[0.1, 0.2, 0.3]", (("params", "camera_xyz"), [0.1, 0.2, 0.3])),
    ("params.gain = 1e-3", (("params", "gain"), 1e-3)),
    ("allow_motion=true", (("allow_motion",), True)),
])
def test_parse_override(item, expected):
    assert parse_override(item) == expected


def test_overrides_apply_and_are_validated(tmp_path):
    path = write_session(tmp_path)
    cfg = load(path, ["seed=7", 'params.detector="kaze"', "params.frames=9", "devices.camera.fx=80"])
    assert cfg.seed == 7 and cfg.params["detector"] == "kaze" and cfg.params["frames"] == 9
    assert cfg.devices["camera"]["fx"] == 80
    with pytest.raises(ConfigError, match=r"params.detector \(from --set\): 'surf' is not one of"):
        load(path, ["params.detector=surf"])
    with pytest.raises(ConfigError, match=r"devices.camera.backend.*unknown camera backend 'opencvv'.*did you mean 'opencv'"):
        load(path, ['devices.camera.backend="opencvv"'])


@pytest.mark.parametrize("item, pattern", [
    ("seed", r"--set 'seed': expected KEY=VALUE"),
    ("seed=", r"no value after '='"),
    ("seed=[1,", r"is not valid TOML"),
    ("params.x=1 2", r"is not valid TOML"),
    ("a..b=1", r"not a valid dotted key"),
    ("=3", r"not a valid dotted key"),
    ("seed.x=1", r"seed is an integer in the session, not a table"),
    ("allow_motion=True", r"TOML booleans are lowercase: allow_motion=true"),
    ("params.gain=1,5", r"is not valid TOML"),
])
def test_malformed_set_is_one_clear_error(tmp_path, item, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load(write_session(tmp_path), [item])


BAD = [
    # (session text, regex the single message must match: the key or line and what was expected)
    (VALID.replace('seed = 3', 'seed = = 3'), r"TOML syntax error: .*line 3"),
    (VALID.replace('plugin = "probe"\n', ''), r"plugin: missing; a session needs name, plugin, seed"),
    (VALID.replace('seed = 3', 'seed = "three"'), r"seed \(line 3\): expected an integer, got 'three'"),
    (VALID.replace('seed = 3', 'seed = 3.5'), r"seed \(line 3\): expected an integer"),
    (VALID.replace('seed = 3', 'seed = -1'), r"seed \(line 3\): expected a non-negative integer"),
    (VALID.replace('seed = 3', 'sede = 3'), r"sede \(line 3\): unknown key \(did you mean 'seed'\?\)"),
    (VALID.replace('frames = 4', 'framez = 4'), r"params.framez \(line 11\): unknown parameter.*did you mean 'frames'"),
    (VALID.replace('frames = 4', 'frames = "4"'), r"params.frames \(line 11\): expected an integer"),
    (VALID.replace('frames = 4', 'frames = 0'), r"params.frames.*below the minimum"),
    (VALID.replace('gain = 3.0', 'gain = nan'), r"params.gain \(line 12\): expected a finite number, got nan"),
    (VALID.replace('[devices.camera]', '[devices.camra]'), r"devices.camra \(line 6\): .*no device role 'camra'.*did you mean 'camera'"),
    (VALID.replace('backend = "test-fake"', 'backend = "opencvv"'), r"devices.camera.backend \(line 7\): unknown camera backend 'opencvv'.*did you mean 'opencv'.*valid: .*sim"),
    (VALID.replace('backend = "test-fake"\n', ''), r"devices.camera.backend: missing; valid camera backends:"),
    (VALID.replace('plugin = "probe"', 'plugin = "prob"'), r"plugin \(line 2\): unknown plugin 'prob'.*did you mean 'probe'.*available plugins: probe"),
    (VALID.replace('[devices.camera]\nbackend = "test-fake"\nwidth = 64\n', ''), r"devices.camera: missing; plugin 'probe' needs a camera"),
    (VALID.replace('name = "probe-test"', 'name = "../up"'), r"name \(line 1\): '../up' cannot name a run folder"),
    (VALID + "\n[output]\nar_frame = true\n", r"output.ar_frame \(line 15\): unknown key \(did you mean 'ar_frames'\?\)"),
    (VALID + "\n[output]\nar_every = 0\n", r"output.ar_every.*>= 1"),
    ("", r"the session file is empty"),
    ("# only a comment\n\n", r"the session file is empty"),
]


@pytest.mark.parametrize("text, pattern", BAD)
def test_bad_session_is_one_clear_error(tmp_path, text, pattern):
    path = write_session(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load(path)
    message = str(info.value)
    assert message.startswith(str(path) + ": ")
    assert "\n" not in message
    import re
    assert re.search(pattern, message), message


def test_a_byte_order_mark_is_tolerated(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + VALID.encode())
    assert load(path).name == "probe-test"


def test_binary_and_non_utf8_files(tmp_path):
    path = tmp_path / "bin.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    with pytest.raises(ConfigError, match=r"bin.toml: is a binary file"):
        load(path)
    path.write_bytes(b'name = "x"\nplugin = "\xff\xfe"\n')
    with pytest.raises(ConfigError, match=r"bin.toml: line 2: not UTF-8 text"):
        load(path)
    with pytest.raises(ConfigError, match=r"no such session file"):
        load(tmp_path / "nope.toml")


@pytest.mark.parametrize("text, key", [(t, p.split(" ")[0].split("\\")[0]) for t, p in BAD[:6]])
def test_cli_exits_2_with_one_line_and_no_traceback(tmp_path, monkeypatch, capsys, text, key):
    monkeypatch.syspath_prepend(str(make_dist(tmp_path / "dist")))
    path = write_session(tmp_path, text)
    assert cli.main(["run", str(path), "--quiet", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"surgapp: error: {path}: ") and err.count("\n") == 1
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # bad input never starts a run


def test_cli_bad_set_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(make_dist(tmp_path / "dist")))
    path = write_session(tmp_path)
    assert cli.main(["run", str(path), "--set", "params.gain=[1,"]) == 2
    assert "--set 'params.gain=[1,'" in capsys.readouterr().err


def test_check_prints_resolved_session(tmp_path, monkeypatch, capsys):
    import tomllib
    monkeypatch.syspath_prepend(str(make_dist(tmp_path / "dist")))
    path = write_session(tmp_path)
    assert cli.main(["run", str(path), "--check", "--set", "seed=11"]) == 0
    resolved = tomllib.loads(capsys.readouterr().out)
    assert resolved["seed"] == 11 and resolved["params"]["detector"] == "orb"


def test_a_plugin_validator_raising_value_error_is_still_one_config_error(tmp_path):
    class Picky(ProbePlugin):
        def validate(self, params):
            raise ValueError("gain and step disagree")

    path = write_session(tmp_path)
    with pytest.raises(ConfigError, match=r"probe-test.toml: params \(line 10\): plugin 'probe' rejected the "
                                          r"parameters: ValueError: gain and step disagree"):
        load_session(path, catalog=Catalog({"probe": Picky}))
