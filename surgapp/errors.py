"""Exception types shared by the core, the devices and the plugins.

Every error a user can cause carries a message that names the problem and the fix;
the CLI and the GUI show ``str(error)`` and never a traceback for these.
"""


class SurgappError(Exception):
    """Base class of every error surgapp raises on purpose."""


class ConfigError(SurgappError):
    """A session file, a ``--set`` override or a plugin parameter is invalid (CLI exit code 2)."""


class DeviceError(SurgappError):
    """A device cannot be opened, stopped delivering, or refused a command."""


class MotionRefused(DeviceError):
    """A robot refused a motion: unreachable, outside limits, not allowed, or computed from stale poses."""


class PluginError(SurgappError):
    """A plugin failed to load or reported a user-facing failure."""


class Cancelled(SurgappError):
    """The run was cancelled by the user (Stop button or Ctrl-C)."""


class StopSignal(KeyboardInterrupt):
    """SIGTERM asked the run to stop.  Raised like Ctrl-C's KeyboardInterrupt (a BaseException), so a plugin's
    ``except Exception`` around a step cannot swallow it and the run ends as cancelled at once."""


class EndOfStream(DeviceError):
    """A recorded source (video file, playback folder) has no more data: a normal end of run for batch plugins."""
