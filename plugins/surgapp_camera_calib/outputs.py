"""The files a calibration run writes: calibrations (JSON + OpenCV YAML, ``params.save_to``) and registry
calibration files (``registry.save``, ``params.frames_file``); an existing user file is refused unless
``params.overwrite`` (then kept as ``.bak``), always with a one-line ConfigError."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import FileExistsRefused
from surgapp.vision.calibration import CameraCalibration, save_calibration


def write_calibration(calib: CameraCalibration, artifacts: Path, save_to: str, overwrite: bool,
                      stem: str = "calibration") -> list[Path]:
    """artifacts/<stem>.json + .yaml, and ``save_to`` when given."""
    files = [save_calibration(Path(artifacts) / f"{stem}.json", calib),
             save_calibration(Path(artifacts) / f"{stem}.yaml", calib)]
    if save_to:
        try:
            files.append(save_calibration(save_to, calib, overwrite=overwrite))
        except FileExistsRefused as exc:  # created while we calibrated: the check at validation passed
            raise ConfigError(f"params.save_to: {exc}; set params.overwrite = true to replace it") from None
    return files


def write_edge(ctx: Any, parent: str, child: str, T: np.ndarray, *, source: str, meta: dict, note: str,
               name: str, config: dict) -> list[Path]:
    """A registry calibration file holding the one static edge T_parent_child: artifacts/<name> and
    ``params.frames_file``."""
    from surgapp.frames import FrameRegistry
    reg = FrameRegistry()
    reg.set(parent, child, T, static=True, source=source, meta=meta)
    files = [reg.save(ctx.artifacts / name, note=note)]
    if config["frames_file"]:
        try:
            files.append(reg.save(config["frames_file"], overwrite=config["overwrite"], note=note))
        except FileExistsRefused as exc:
            raise ConfigError(f"params.frames_file: {exc}; set params.overwrite = true to replace it") from None
    return files
