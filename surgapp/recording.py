"""The session's rerun recording (rerun-sdk 0.41): the API plugins log through.

CONTRACT (implemented by the core-runtime work): every method below exists with this signature.
``rec`` is the underlying ``rr.RecordingStream`` for anything the helpers do not cover.
Entities are plugin-chosen paths such as ``"glenoid/camera"``; the registry mirror lives under
``"world/..."`` following the frame tree.  Timelines: ``frame`` (sequence) and ``time`` (duration s).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


class Recorder:
    def __init__(self, path: Path | None, application_id: str = "surgapp", recording_id: str | None = None) -> None:
        """Open a recording saved to ``path`` (.rrd), or an in-memory one that is discarded when None."""
        raise NotImplementedError

    rec: Any  # rr.RecordingStream

    def set_frame(self, index: int) -> None: ...
    def set_time(self, seconds: float) -> None: ...
    def log_image(self, entity: str, image_bgr: np.ndarray, *, K: np.ndarray | None = None,
                  compress: bool = True) -> None:
        """Camera image (BGR uint8); with K also a Pinhole (RDF) at ``entity``."""
    def log_points2d(self, entity: str, points: np.ndarray, *, colors: Any = None, radii: float | None = None,
                     labels: Any = None) -> None: ...
    def log_lines2d(self, entity: str, strips: list[np.ndarray], *, colors: Any = None) -> None: ...
    def log_points3d(self, entity: str, points: np.ndarray, *, colors: Any = None, radii: float | None = None) -> None: ...
    def log_lines3d(self, entity: str, strips: list[np.ndarray], *, colors: Any = None) -> None: ...
    def log_transform(self, entity: str, T: np.ndarray) -> None:
        """A 4x4 pose of ``entity`` relative to its parent entity (metres)."""
    def log_scalar(self, entity: str, value: float) -> None: ...
    def log_text(self, entity: str, text: str, level: str = "INFO") -> None: ...
    def mirror(self, frames: Any, root: str = "world") -> None:
        """Subscribe to a FrameRegistry and log every edge change as Transform3D under ``root``."""
    def send_blueprint(self, blueprint: Any) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...
