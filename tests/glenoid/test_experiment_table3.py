"""Table III from navigation trials: selected = positions traversed, rejected = the paths passed over at the
start; trials that flagged failure, had no rejected path or no poses on it are excluded (as in the paper)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgapp_glenoid.protocol import table3_from_trials
from surgapp_glenoid.records import FrameRecord


def _rec(d: int, s: int, rot: float, trans: float, ok: bool = True) -> FrameRecord:
    acc = ok and rot < 10 and trans < 4
    return FrameRecord("A", "SIFT-EPnP", 200 + s, d, 0, 0, True, ok, 50.0, 10.0, 1.0,
                       rot if ok else math.nan, trans if ok else math.nan, acc)


def test_selected_and_rejected_paths_closed_form():
    # trial 0: started on direction 1, switched to 2 at stop 2; direction 0 rejected at the start
    trial0 = {"outcome": "reached", "rejected_directions": [0, 2],
              "path": [{"direction": 1}, {"direction": 1}, {"direction": 2}]}
    recs0 = ([_rec(1, s, 1.0 + s, 1.0 + s) for s in range(3)] + [_rec(2, s, 2.0, 2.0) for s in range(3)]
             + [_rec(0, s, 20.0, 40.0) for s in range(3)])
    failed = {"outcome": "failure_flagged", "rejected_directions": [0], "path": [{"direction": 1}]}
    no_poses = {"outcome": "reached", "rejected_directions": [0], "path": [{"direction": 1}]}
    recs2 = [_rec(1, 0, 1.0, 1.0), _rec(0, 0, 0, 0, ok=False)]
    t3 = table3_from_trials([trial0, failed, no_poses], {0: recs0, 1: [], 2: recs2})
    assert t3["trials"] == [0]
    assert [e["trial"] for e in t3["excluded"]] == [1, 2]
    # selected: (1,0) (1,1) (2,2) -> rot 1, 2, 2 ; rejected: directions 0 and 2 at every stop
    assert t3["selected"]["median_rot_deg"] == pytest.approx(2.0)
    assert t3["selected"]["within_tolerance_pct"] == pytest.approx(100.0)
    rej_rot = [2.0, 2.0, 2.0, 20.0, 20.0, 20.0]
    assert t3["rejected"]["median_rot_deg"] == pytest.approx(float(np.median(rej_rot)))
    assert t3["rejected"]["within_tolerance_pct"] == pytest.approx(50.0)
    assert t3["relative_difference"]["within_tolerance"] == pytest.approx(1.0)


def test_no_qualifying_trial_is_said_so():
    t3 = table3_from_trials([{"outcome": "failure_flagged", "rejected_directions": [], "path": []}], {0: []})
    assert t3["selected"] is None and "no trial" in t3["note"]
