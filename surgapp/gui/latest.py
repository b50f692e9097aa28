"""A latest-value mailbox between threads: a live view wants the newest state, never a backlog.

A queue between a 30 Hz producer and a slower consumer grows without bound and every frame shown is
older than the last; a one-item slot that the producer overwrites keeps the consumer at most one
item behind and counts what it skipped.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class Closed(Exception):
    """The slot was closed: the consumer should stop."""


class LatestSlot(Generic[T]):
    """One item: ``put`` replaces what is waiting (counted in ``dropped``), ``take`` waits for an item."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: T | None = None
        self._full = False
        self._closed = False
        self._busy = False
        self.put_count = 0
        self.dropped = 0

    def put(self, item: T) -> None:
        """Offer the newest item; an item not yet taken is dropped (never blocks)."""
        with self._cv:
            if self._full:
                self.dropped += 1
            self._item, self._full = item, True
            self.put_count += 1
            self._cv.notify_all()

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item (emptying the slot), or None after ``timeout`` s; Closed once closed.

        The consumer counts as busy from ``take`` until its next ``take`` (see ``wait_idle``)."""
        with self._cv:
            self._busy = False
            self._cv.notify_all()
            if not self._cv.wait_for(lambda: self._full or self._closed, timeout):
                return None
            if self._closed:
                raise Closed()
            item, self._item, self._full = self._item, None, False
            self._busy = True
            return item

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no item is waiting and the consumer is back in ``take``; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: (not self._full and not self._busy) or self._closed, timeout)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
