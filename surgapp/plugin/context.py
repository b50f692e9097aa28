"""What the core hands a plugin's ``run``: registry, devices, recorder, progress, cancellation, RNG."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Protocol

import numpy as np

from surgapp.errors import Cancelled, EndOfStream

if TYPE_CHECKING:
    from surgapp.devices.base import CameraFrame
    from surgapp.devices.live import CameraReader
    from surgapp.frames import FrameRegistry
    from surgapp.recording import Recorder
    from surgapp.plugin.visuals import VisualSink


class Progress(Protocol):
    """Progress reporting: the CLI draws a rich bar, the GUI a progress bar, tests count calls."""

    def total(self, n: int) -> None: ...
    def advance(self, k: int = 1) -> None: ...
    def message(self, text: str) -> None: ...


class NullProgress:
    """A Progress that reports nowhere (batch use from Python, tests)."""

    def total(self, n: int) -> None:
        pass

    def advance(self, k: int = 1) -> None:
        pass

    def message(self, text: str) -> None:
        pass


@dataclass
class RunContext:
    """Everything a plugin may use while it runs.  Built by the session runner, never by plugins.

    ``world`` is the shared simulation (a ``surgapp.sim.SimWorld``) when the session has simulated
    devices, else None.  Plugins use it only to stage reproduction experiments (switch a dataset's
    lighting or target); their measurement logic uses devices and the registry alone.
    """

    frames: "FrameRegistry"
    devices: Mapping[str, Any]
    recorder: "Recorder"
    artifacts: Path
    seed: int
    rng: np.random.Generator
    log: logging.Logger
    progress: Progress = field(default_factory=NullProgress)
    cancel_check: Callable[[], bool] = lambda: False
    visuals: "VisualSink | None" = None
    world: Any = None
    session: Mapping[str, Any] = field(default_factory=dict)

    def cancelled(self) -> bool:
        """True once the user asked to stop."""
        return bool(self.cancel_check())

    def check_cancelled(self) -> None:
        """Raise Cancelled if the user asked to stop; call it between units of work."""
        if self.cancel_check():
            raise Cancelled("run cancelled by the user")

    def device(self, role: str) -> Any:
        """The opened device for ``role``; a clear error when the session configured none."""
        try:
            return self.devices[role]
        except KeyError:
            from surgapp.errors import ConfigError
            raise ConfigError(f"this run needs a [devices.{role}] table in the session file; "
                              f"configured roles: {', '.join(self.devices) or 'none'}") from None

    def frames_of(self, role: str = "camera", max_frames: int | None = None, *,
                  show: bool = True) -> Iterator["CameraFrame"]:
        """The camera loop every camera plugin needs: frames of the device ``role`` until ``max_frames``
        (None or 0: until the stream ends), checking cancellation before each grab and advancing progress
        after each frame the caller handled.

        A recorded source's EndOfStream ends the iteration (logged, not raised); Cancelled is raised as by
        ``check_cancelled``.  With ``max_frames`` the progress total is set to it.

        A live camera (``Camera.live``) in a run with a view (``visuals``) is read on its own thread
        (``surgapp.devices.live.CameraReader``): every frame goes to the view as it arrives
        (``VisualSink.show_live``), the loop gets the newest frame it has not had yet.  ``show=False``: the
        view shows another camera (``live_view``, e.g. the scope a tracked tool is drawn over), this one is
        read by the loop alone.
        """
        camera = self.device(role)
        if max_frames:
            self.progress.total(int(max_frames))
        reader = None
        shown: set[str] = set()  # the frames (camera names) the reader showed live, ended with it
        if show and self.visuals is not None and getattr(camera, "live", False):
            from surgapp.devices.live import CameraReader
            sink = self.visuals

            def show_live(frame: "CameraFrame") -> None:
                shown.add(frame.frame)
                sink.show_live(frame)
            reader = CameraReader(camera, show_live).start()
        source = reader or camera
        n = 0
        try:
            while not max_frames or n < max_frames:
                self.check_cancelled()
                try:
                    frame = source.grab()
                except EndOfStream as end:
                    self.log.info("%s: end of stream after %d frames: %s", role, n, end)
                    return
                yield frame
                n += 1
                self.progress.advance()
        finally:
            if reader is not None:
                reader.close()
                for name in shown:
                    self.visuals.end_live(name)
                self.log.info("%s: %d frames shown live, %d of them not handed to the plugin", role,
                              reader.delivered, reader.skipped)

    def live_view(self, role: str) -> "CameraReader | None":
        """Show the live camera ``role`` in the view at its own rate while the plugin reads another one with
        ``frames_of(..., show=False)`` (a tool tracked in one camera drawn over a second one's video): a
        started ``CameraReader`` whose ``latest()`` is its newest frame; the caller closes it.  None when
        the run has no view or the camera is not live (the plugin then shows that camera's frames itself).
        (Its frames stay the picture after it is closed, until another camera is shown live.)"""
        camera = self.device(role)
        if self.visuals is None or not getattr(camera, "live", False):
            return None
        from surgapp.devices.live import CameraReader
        return CameraReader(camera, self.visuals.show_live).start(yield_cpu=False)
