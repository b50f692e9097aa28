"""The prediction's motion bounds add the endoscope's own motion as sessions/needle-sim.toml scripts it: a changed
session must not leave ``continuity``'s SCOPE_* terms stale silently."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from surgapp.sim.needle import _FREE_XYZ
from surgapp_needle_ar import continuity

SESSION = Path(__file__).resolve().parents[2] / "sessions" / "needle-sim.toml"


def test_the_scope_terms_are_needle_sims_endoscope_motion():
    bodies = {b["name"]: b for b in tomllib.loads(SESSION.read_text())["sim"]["bodies"]}
    motion = bodies["endoscope"]["motion"]
    assert sorted(m["kind"] for m in motion) == ["rotate", "sine"]  # another term would need its own bound
    sway = next(m for m in motion if m["kind"] == "sine")
    turn = next(m for m in motion if m["kind"] == "rotate")
    assert (sway["amplitude"], sway["frequency"]) == (continuity.SCOPE_SWAY_M, continuity.SCOPE_SWAY_HZ)
    assert math.radians(turn["amplitude"]) == pytest.approx(continuity.SCOPE_TURN_RAD)
    assert turn["frequency"] == continuity.SCOPE_TURN_HZ
    # the needle's farthest from the marker: its anchor's distance plus the free script's largest excursion
    anchor = np.linalg.norm(np.subtract(bodies["needle"]["xyz"], bodies["endoscope"]["xyz"]))
    excursion = math.hypot(*(sum(a for a, _ in axis) for axis in _FREE_XYZ))
    assert anchor + excursion <= continuity.SCOPE_REACH_M < anchor + excursion + 0.005
