"""The offline part of the calibration (steps 1 and 2) saved to and loaded from a JSON file.

g_McC and g_MpP stay valid while the markers stay on the camera and on the PSM base, and the identified
DH table while the same arm carries the same tool: a file carries the robot's id and the tool, and loading
it for another robot or tool is refused with the reason (a silent mix-up would move the wrong arm by the
wrong kinematics).  Written atomically, never over an existing file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import validate_T
from surgapp.kinematics.dh import DHJoint, DHTable
from surgapp.results.fileio import atomic_write_json

FORMAT, VERSION = "surgapp-dvrk-calibration", 1


def save(path: str | Path, *, robot_id: str, tool: str, T_Mc_C: np.ndarray, T_Mp_P: np.ndarray, table: DHTable,
         camera: str = "", note: str = "") -> Path:
    return atomic_write_json(path, {"format": FORMAT, "version": VERSION, "robot_id": robot_id, "tool": tool,
                                    "camera": camera, "note": note, "T_Mc_C": np.asarray(T_Mc_C).tolist(),
                                    "T_Mp_P": np.asarray(T_Mp_P).tolist(), "dh_table": table.as_dict()})


def load(path: str | Path, *, robot_id: str, tool: str, like: DHTable | None = None) -> dict[str, Any]:
    """T_Mc_C, T_Mp_P and the DH table from ``path``; ConfigError naming the file and the problem."""
    p = Path(path)
    where = f"params.calibration_file ({p})"
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such file; run the calibration (steps 1-2) first, it saves one in the "
                          f"run's artifacts") from None
    except (OSError, ValueError) as err:
        raise ConfigError(f"{where}: not a readable JSON file ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
        raise ConfigError(f"{where}: not a dvrk_calib calibration file (format {FORMAT!r} version {VERSION})")
    for key, mine, what in (("robot_id", robot_id, "robot"), ("tool", tool, "tool")):
        if data.get(key) != mine:
            raise ConfigError(f"{where}: made for {what} {data.get(key)!r}, this session's {what} is {mine!r}: the "
                              f"markers' offsets and the kinematics belong to that {what}; calibrate this one "
                              f"(steps 1-2) or name its own file")
    try:
        return {"T_Mc_C": validate_T(data["T_Mc_C"], "T_Mc_C"), "T_Mp_P": validate_T(data["T_Mp_P"], "T_Mp_P"),
                "table": table_from_dict(data["dh_table"], like), "meta": {k: data.get(k) for k in ("camera", "note")}}
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{where}: incomplete or invalid calibration ({err})") from None


def table_from_dict(d: dict, like: DHTable | None = None) -> DHTable:
    """The inverse of ``DHTable.as_dict``; speed limits are not saved: taken from ``like`` (the robot's nominal)."""
    if d.get("convention") != "modified":
        raise ValueError(f"DH convention {d.get('convention')!r}; only 'modified' is supported")
    speed = [j.max_velocity for j in like.joints] if like is not None else [1.0] * len(d["joints"])
    if len(speed) != len(d["joints"]):
        raise ValueError(f"the file's table has {len(d['joints'])} joints, the robot {len(speed)}")
    joints = tuple(DHJoint(j["name"], j["kind"], float(j["alpha"]), float(j["a"]), float(j["theta"]), float(j["d"]),
                           float(j["lower"]), float(j["upper"]), v) for j, v in zip(d["joints"], speed))
    tip = validate_T(d["T_last_tip"], "T_last_tip")
    return DHTable(joints=joints, tip=tuple(np.asarray(tip, float).reshape(-1)))
