"""Active approach navigation (paper 001, Sec. III-F and Fig. 3).

Sample the starting positions (one per approach direction, at the farthest distance), rank them by
R (ties by the mean SVM decision function), start from the best one and approach the target, stopping
at each distance to re-evaluate R.  When R falls below the threshold, try the other directions at the
current distance in the starting rank order; switch to the first that passes, or, when none does, stop
and flag "localization failure — user intervention needed".

A position where the pipeline returned no pose at all has R undefined: it is marked as such, ranked
last and treated as failing.  The logic only sees an ``evaluate(direction, stop)`` callback, so it runs
the same against the robot, a recorded workspace, or a constructed R map in a test.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

from surgapp.errors import ConfigError

FAILURE_MESSAGE = "localization failure — user intervention needed"
REACHED = "reached"
FAILURE_FLAGGED = "failure_flagged"
#: The typed navigation state (surgapp.plugin.Status) the run publishes for panels: fields R (NaN when
#: undefined), R_defined, threshold, passes, state, handover, trial, dataset (and message at a trial's end).
STATUS_KEY = "glenoid/status"


@dataclass(frozen=True)
class Evaluation:
    """The consensus at one position: R (None when no frame gave a pose), mean decision, counts."""

    R: float | None
    decision_mean: float = math.nan
    n_frames: int = 0
    n_poses: int = 0
    reachable: bool = True

    def passes(self, threshold: float) -> bool:
        return self.reachable and self.R is not None and self.R >= threshold

    @property
    def undefined(self) -> bool:
        return self.R is None


@dataclass(frozen=True)
class Stop:
    """One evaluation the navigator made, in order: where, why, and what it found."""

    direction: int
    stop: int
    distance: float
    purpose: str  # "start" | "approach" | "alternative"
    R: float | None
    decision_mean: float
    passed: bool
    reachable: bool = True


@dataclass
class Trial:
    """A whole navigation trial: the starting ranking, every stop, the path traversed and the outcome."""

    directions: list[tuple[float, float]]
    distances: list[float]
    threshold: float
    start_ranking: list[int] = field(default_factory=list)
    stops: list[Stop] = field(default_factory=list)
    path: list[tuple[int, int]] = field(default_factory=list)  # (direction, stop) traversed, in order
    outcome: str = ""
    message: str = ""
    conditions: dict = field(default_factory=dict)  # what the trial ran under (e.g. where the lamp stood)

    @property
    def selected_direction(self) -> int | None:
        return self.path[0][0] if self.path else None

    @property
    def rejected_directions(self) -> list[int]:
        """Directions ranked below the selected one at the start (every path not taken), best first."""
        chosen = self.selected_direction
        return [d for d in self.start_ranking if d != chosen]

    @property
    def rejected_at_start(self) -> list[int]:
        """Starting directions the system rejected outright: R below the threshold, undefined or unreachable
        at the first distance (the paper's "initial path directly rejected", Sec. V-D), best first."""
        chosen = self.selected_direction
        failed = {s.direction for s in self.stops if s.purpose == "start" and not s.passed}
        return [d for d in self.start_ranking if d != chosen and d in failed]

    def to_json(self) -> dict:
        evals = {(s.direction, s.stop): s for s in self.stops}
        start = [{"direction": d, "theta_deg": self.directions[d][0], "phi_deg": self.directions[d][1],
                  "R": evals[(d, 0)].R, "decision_mean": _num(evals[(d, 0)].decision_mean),
                  "reachable": evals[(d, 0)].reachable} for d in self.start_ranking]
        path = [{"direction": d, "theta_deg": self.directions[d][0], "phi_deg": self.directions[d][1],
                 "distance_m": self.distances[s], "R": evals[(d, s)].R} for d, s in self.path]
        return {"threshold": self.threshold, "start_ranking": start, "path": path,
                "R_at_stops": [{**asdict(s), "decision_mean": _num(s.decision_mean)} for s in self.stops],
                "outcome": self.outcome, "message": self.message,
                "selected_direction": self.selected_direction, "rejected_directions": self.rejected_directions,
                "rejected_at_start": self.rejected_at_start, "conditions": self.conditions}


def rank(evaluations: Sequence[Evaluation]) -> list[int]:
    """Indices best first: reachable and defined R first, by R, then by mean decision (paper III-F)."""
    def key(i: int):
        e = evaluations[i]
        if not e.reachable or e.R is None:
            return (1, 0.0, 0.0, i)
        dm = e.decision_mean if math.isfinite(e.decision_mean) else -math.inf
        return (0, -e.R, -dm, i)
    return sorted(range(len(evaluations)), key=key)


def navigate(directions: Sequence[tuple[float, float]], distances: Sequence[float], threshold: float,
             evaluate: Callable[[int, int], Evaluation],
             on_stop: Callable[[Stop], None] | None = None) -> Trial:
    """Run one trial.  ``distances`` go from the start (farthest) to the goal; ``evaluate(d, s)`` samples
    direction ``d`` at stop ``s`` (moving the robot there when it is real)."""
    if len(directions) < 1 or len(distances) < 1:
        raise ConfigError("navigation needs at least one direction and one distance")
    if list(distances) != sorted(distances, reverse=True):
        raise ConfigError(f"navigation distances must decrease toward the target, got {list(distances)}")
    if not 0.0 < threshold <= 1.0:
        raise ConfigError(f"navigation threshold R must be in (0, 1], got {threshold}")
    trial = Trial([tuple(d) for d in directions], [float(x) for x in distances], float(threshold))
    cache: dict[tuple[int, int], Evaluation] = {}

    def look(d: int, s: int, purpose: str) -> Evaluation:
        if (d, s) not in cache:
            e = evaluate(d, s)
            cache[(d, s)] = e
            stop = Stop(d, s, trial.distances[s], purpose, e.R, e.decision_mean, e.passes(threshold), e.reachable)
            trial.stops.append(stop)
            if on_stop:
                on_stop(stop)
        return cache[(d, s)]

    starts = [look(d, 0, "start") for d in range(len(directions))]
    trial.start_ranking = rank(starts)
    current = next((d for d in trial.start_ranking if starts[d].passes(threshold)), None)
    if current is None:
        return _flag(trial, 0, "no starting position reaches R >= %.2f" % threshold)
    trial.path.append((current, 0))
    for s in range(1, len(distances)):
        if not look(current, s, "approach").passes(threshold):
            alternatives = [d for d in trial.start_ranking if d != current]
            current = next((d for d in alternatives if look(d, s, "alternative").passes(threshold)), None)
            if current is None:
                return _flag(trial, s, "no direction at %.3f m reaches R >= %.2f" % (distances[s], threshold))
        trial.path.append((current, s))
    trial.outcome = REACHED
    trial.message = "reached %.3f m with R >= %.2f along the whole approach" % (distances[-1], threshold)
    return trial


def _flag(trial: Trial, stop: int, why: str) -> Trial:
    trial.outcome = FAILURE_FLAGGED
    trial.message = f"{FAILURE_MESSAGE}: {why}"
    return trial


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None
