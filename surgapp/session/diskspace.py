"""A full disk stops a run at once, with one line, instead of losing what follows silently.

rerun writes its recording from a background thread: when the disk fills up, that thread ends ("file-writer
thread shut down prematurely") while the run goes on logging into nothing.  So the recorder asks a
``SpaceGuard`` before it logs: the guard checks the free space of the recording's disk every
``check_every_bytes`` of logged payload and raises ``DiskFullError`` once less than a reserve is left, while
what was written so far is still a readable recording and run.json can still be written.  Files written with
``surgapp.results.fileio`` turn ENOSPC into the same error, naming the file and its size.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

from surgapp.errors import SurgappError

MiB = 1 << 20


class DiskFullError(SurgappError):
    """The disk a run writes to is (nearly) full; the message names the file, the space needed and the fix."""


def free_bytes(folder: str | Path) -> int:
    """Free bytes on the file system holding ``folder`` (for an unprivileged user)."""
    return shutil.disk_usage(folder).free


def disk_full_message(target: str | Path, needed: int, free: int | None = None) -> str:
    """The one line a user sees: which file, how much space it needed, what was free, what to do."""
    target = Path(target)
    if free is None:
        try:
            free = free_bytes(target.parent if not target.is_dir() else target)
        except OSError:
            free = 0
    return (f"{target}: the disk is full ({_mib(free)} free, about {_mib(needed)} needed); free some space or "
            f"write the run elsewhere with --out DIR")


def is_disk_full(exc: BaseException) -> bool:
    """True for the OSErrors a full disk (or quota) raises."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


class SpaceGuard:
    """Checks a folder's free space as bytes are logged into it; raises DiskFullError below the reserve.

    The reserve is at least ``reserve_bytes`` and four times the largest payload seen, so the writes still
    in flight (rerun batches in memory), the recording's footer and run.json fit after the guard stops.
    """

    def __init__(self, target: str | Path, *, reserve_bytes: int = MiB, check_every_bytes: int = 256 * 1024) -> None:
        self.target = Path(target)
        self.folder = self.target.parent
        self.reserve_bytes = int(reserve_bytes)
        self.check_every_bytes = int(check_every_bytes)
        self._since = check_every_bytes  # check at the first payload
        self._largest = 0
        self.tripped: str | None = None

    def account(self, nbytes: int) -> None:
        """Note ``nbytes`` about to be written; check the disk when enough has accumulated."""
        if self.tripped is not None:
            raise DiskFullError(self.tripped)
        self._largest = max(self._largest, int(nbytes))
        self._since += int(nbytes)
        if self._since >= self.check_every_bytes:
            self._since = 0
            self.check()

    def check(self) -> None:
        needed = max(self.reserve_bytes, 4 * self._largest)
        try:
            free = free_bytes(self.folder)
        except OSError:
            return  # the folder vanished or cannot be asked: the write itself will say what is wrong
        if free < needed:
            self.tripped = disk_full_message(self.target, needed, free)
            raise DiskFullError(self.tripped)


def _mib(n: int) -> str:
    return f"{n / MiB:.1f} MiB" if n >= MiB / 10 else f"{n / 1024:.0f} KiB"
