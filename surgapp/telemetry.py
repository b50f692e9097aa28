"""No usage data leaves the machine: rerun's analytics are off in every rerun program surgapp starts.

The rerun viewer (native and web) reports anonymous usage statistics unless its configuration file,
``$XDG_CONFIG_HOME/rerun/analytics.json``, says otherwise; rerun 0.41 has no environment variable that
turns them off.  surgapp therefore starts rerun programs with ``XDG_CONFIG_HOME`` pointing at a folder of
its own (``<user config>/surgapp/rerun``) whose analytics file rerun itself wrote with
``rerun analytics disable`` — the user's own rerun settings are left as they are.

Opt in: set ``SURGAPP_RERUN_ANALYTICS=1`` (then rerun's own configuration applies, see
``rerun analytics config``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Mapping

OPT_IN_ENV = "SURGAPP_RERUN_ANALYTICS"


def analytics_opted_in(environ: Mapping[str, str] | None = None) -> bool:
    """True when the user asked to let rerun collect its usage statistics."""
    value = (os.environ if environ is None else environ).get(OPT_IN_ENV, "")
    return value.strip().lower() in ("1", "true", "yes", "on")


def rerun_command() -> list[str]:
    """How to start the rerun CLI of the installed rerun-sdk."""
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def config_home(environ: Mapping[str, str] | None = None) -> Path:
    """The XDG config folder rerun programs started by surgapp get (analytics disabled in it)."""
    env = os.environ if environ is None else environ
    user_config = Path(env.get("XDG_CONFIG_HOME") or Path(env.get("HOME", "~")).expanduser() / ".config")
    return user_config / "surgapp" / "rerun"


def rerun_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for a rerun subprocess: ``environ`` (default: this process's) with analytics off,
    unless the user opted in."""
    env = dict(os.environ if environ is None else environ)
    if analytics_opted_in(env):
        return env
    home = config_home(env)
    _ensure_disabled(home, env)
    env["XDG_CONFIG_HOME"] = str(home)
    return env


def _ensure_disabled(home: Path, env: dict[str, str]) -> None:
    """Have rerun write its analytics file under ``home`` with analytics disabled (once)."""
    path = home / "rerun" / "analytics.json"
    if _disabled(path):
        return
    home.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run(rerun_command() + ["analytics", "disable"], env={**env, "XDG_CONFIG_HOME": str(home)},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60, check=False)
    except (OSError, subprocess.SubprocessError):
        pass
    if not _disabled(path):  # no rerun CLI to ask: write the file in the format rerun 0.41 writes
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(path, {"analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
                                 "config_file_path": str(path), "data_dir_path": str(home / "analytics-data")},
                          overwrite=True, backup=False)  # rerun replaces a file missing any of these keys


def _disabled(path: Path) -> bool:
    try:
        return json.loads(path.read_text(encoding="utf-8")).get("analytics_enabled") is False
    except (OSError, ValueError, AttributeError):
        return False
