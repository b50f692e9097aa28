"""Every sweep of a real arm shown and confirmed before it runs (headless: no Qt here).

Step 2 moves a real PSM through joint sweeps.  Before each one the plugin builds a ``SweepRequest`` (the
sweep's name, its stops and each joint's range, already clipped to the safety limits) and asks a confirmer:

* ``BatchConfirmer``: batch mode has no one to ask; the session's ``allow_motion = true`` is the consent and
  it confirms nothing else (without it every sweep is refused, naming the switch);
* ``PanelChannel`` (the GUI): while the plugin's panel is open (it attaches to ``CHANNEL``) the request waits
  there until the panel, which shows the joint ranges with Confirm / Refuse buttons, answers; the run's
  cancellation ends the wait;
* a simulated arm needs no confirmation (``confirmer_for`` returns None).

Refused: the run stops before that sweep moves anything, with the reason.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any, Callable

from surgapp.errors import Cancelled, PluginError


@dataclass(frozen=True)
class SweepRequest:
    """One sweep about to run: per moving joint its range (rad or m) and kind."""

    sweep: str
    stops: int
    joints: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    kinds: tuple[str, ...]  # "revolute" | "prismatic"

    def rows(self) -> list[tuple[str, str, str]]:
        """(joint, from, to) in deg or mm, for display."""
        def fmt(v: float, kind: str) -> str:
            return f"{v * 1000:.1f} mm" if kind == "prismatic" else f"{math.degrees(v):.1f} deg"
        return [(j, fmt(lo, k), fmt(hi, k)) for j, lo, hi, k in zip(self.joints, self.lower, self.upper, self.kinds)]

    def describe(self) -> str:
        ranges = "; ".join(f"{j} {a} .. {b}" for j, a, b in self.rows())
        return f"sweep {self.sweep} ({self.stops} stops): {ranges}"


def sweep_request(name: str, qs: list, start: Any, joint_names: list[str], kinds: list[str],
                  tol: float = 1e-9) -> SweepRequest:
    """The request for the joint vectors ``qs`` of one sweep, starting from ``start`` (the arm's joints now):
    every joint that moves, with the range it covers."""
    cols = list(zip(*([list(start)] + [list(q) for q in qs])))
    moving = [i for i, c in enumerate(cols) if max(c) - min(c) > tol]
    return SweepRequest(name, len(qs), tuple(joint_names[i] for i in moving),
                        tuple(float(min(cols[i])) for i in moving), tuple(float(max(cols[i])) for i in moving),
                        tuple(kinds[i] for i in moving))


class BatchConfirmer:
    """Batch mode: ``allow_motion`` is the only consent; nothing else is confirmed."""

    def __init__(self, allow_motion: bool, role: str = "psm") -> None:
        self.allow_motion, self.role = bool(allow_motion), role
        self.confirmed: list[SweepRequest] = []

    def __call__(self, request: SweepRequest) -> bool:
        if not self.allow_motion:
            raise PluginError(f"step 2: {request.describe()} would move the real arm; set allow_motion = true in "
                              f"[devices.{self.role}] (or --set devices.{self.role}.allow_motion=true) once the "
                              f"workspace is clear, or run from the GUI, which shows and confirms each sweep")
        self.confirmed.append(request)
        return True


class PanelChannel:
    """Where a request waits for the panel's answer (the plugin's thread blocks, the GUI thread answers)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._answered = threading.Event()
        self._pending: SweepRequest | None = None
        self._answer = False
        self._listeners = 0

    @property
    def listening(self) -> bool:
        """True while a panel is open to answer (the GUI); batch runs have none."""
        return self._listeners > 0

    def attach(self) -> None:
        with self._lock:
            self._listeners += 1

    def detach(self) -> None:
        with self._lock:
            self._listeners = max(0, self._listeners - 1)

    @property
    def pending(self) -> SweepRequest | None:
        return self._pending

    def ask(self, request: SweepRequest, cancelled: Callable[[], bool] = lambda: False,
            poll_s: float = 0.1) -> bool:
        with self._lock:
            self._answered.clear()
            self._pending = request
        try:
            while not self._answered.wait(poll_s):
                if cancelled():
                    raise Cancelled(f"run cancelled while waiting for the operator to confirm {request.sweep}")
            return self._answer
        finally:
            with self._lock:
                self._pending = None

    def answer(self, ok: bool) -> None:
        """The operator's decision on the pending request (ignored when none is pending)."""
        with self._lock:
            if self._pending is None:
                return
            self._answer = bool(ok)
            self._answered.set()


#: The GUI runs one session at a time: its panel and the plugin meet here.
CHANNEL = PanelChannel()


def confirmer_for(ctx: Any, robot: Any, role: str = "psm") -> Callable[[SweepRequest], bool] | None:
    """None for an arm that needs no permission (a simulation); the panel's channel when a panel is open to
    answer (the GUI; every run has a visual sink, so that is what tells them apart); else the batch confirmer.
    A real arm without ``allow_motion``: a PluginError now, naming the switch (step 2 could not run anyway)."""
    guard = getattr(robot, "guard", None)
    if guard is None or not getattr(guard, "requires_permission", False):
        return None
    if not getattr(guard, "allow_motion", False):
        raise PluginError(f"step 2 sweeps the real arm, and [devices.{role}] does not allow motion: set "
                          f"allow_motion = true (or --set devices.{role}.allow_motion=true) once the workspace is "
                          f"clear, or give a saved params.calibration_file to skip steps 1-2")
    batch = BatchConfirmer(True, role)
    if not CHANNEL.listening:
        return batch

    def ask(request: SweepRequest) -> bool:
        return CHANNEL.ask(request, ctx.cancelled)
    return ask
