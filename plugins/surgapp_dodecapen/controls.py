"""Live inputs from the dodecapen panel to a running session: the jaw key.

The GUI runs a session on a worker thread of its own process, so the panel and the run share this module:
the panel sets the key, the run reads it once per frame (``InstrumentMapping.jaw_key``).  Headless runs
never set it (the jaws then open only from the pen's roll, ``params.roll_opens_jaws_deg``).
"""

from __future__ import annotations

import threading


class JawKey:
    """A thread-safe open/closed state of the instrument's jaws, set by a key."""

    def __init__(self) -> None:
        self._open = threading.Event()

    def set(self, is_open: bool) -> None:
        if is_open:
            self._open.set()
        else:
            self._open.clear()

    def toggle(self) -> bool:
        """Flip the state; returns the new one."""
        self.set(not self.is_open())
        return self.is_open()

    def is_open(self) -> bool:
        return self._open.is_set()


#: the one jaw key of this process (one GUI runs one session at a time)
JAW_KEY = JawKey()
