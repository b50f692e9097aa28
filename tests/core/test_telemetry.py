"""rerun's analytics are off in the rerun programs surgapp starts, the user's own rerun settings untouched,
and on again when the user opts in; rerun itself (`rerun analytics config`) is the judge."""

import json
import os
import subprocess

from surgapp import telemetry


def _rerun_says(env: dict) -> dict:
    out = subprocess.run(telemetry.rerun_command() + ["analytics", "config"], env=env, capture_output=True,
                         text=True, timeout=60).stdout
    return json.loads(out[out.index("{"):])


def _env(tmp_path, **extra):
    return {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path / "home"), "XDG_CONFIG_HOME": str(tmp_path / "user-config"),
            **extra}


def test_rerun_programs_get_a_config_home_in_which_rerun_turned_analytics_off(tmp_path):
    base = _env(tmp_path, PATH=os.environ["PATH"])
    env = telemetry.rerun_env(base)
    assert env["XDG_CONFIG_HOME"] == str(tmp_path / "user-config" / "surgapp" / "rerun")
    config = _rerun_says(env)
    assert config["analytics_enabled"] is False
    assert config["config_file_path"].startswith(env["XDG_CONFIG_HOME"])
    assert not (tmp_path / "user-config" / "rerun").exists()  # the user's own rerun configuration is not touched
    assert telemetry.rerun_env(base) == env  # the second time nothing is rewritten


def test_without_the_rerun_cli_surgapp_writes_a_file_rerun_accepts(tmp_path, monkeypatch):
    real = telemetry.rerun_command()
    monkeypatch.setattr(telemetry, "rerun_command", lambda: ["false"])
    env = telemetry.rerun_env(_env(tmp_path, PATH=os.environ["PATH"]))
    monkeypatch.setattr(telemetry, "rerun_command", lambda: real)
    assert _rerun_says(env)["analytics_enabled"] is False  # rerun replaces a file it cannot read: it read this one


def test_opting_in_leaves_the_environment_as_it_is(tmp_path):
    base = _env(tmp_path, SURGAPP_RERUN_ANALYTICS="1")
    assert telemetry.analytics_opted_in(base) and telemetry.rerun_env(base) == base
    assert not telemetry.analytics_opted_in(_env(tmp_path, SURGAPP_RERUN_ANALYTICS="0"))
