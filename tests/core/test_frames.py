"""FrameRegistry semantics, time, interpolation, staleness and error messages against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.session.clock import SimClock
from surgapp.frames import (EdgeInfo, ExtrapolationError, FrameError, FrameRegistry, NoPathError,
                            StaleTransformError)


def rz(a, t=(0, 0, 0)):
    return g.make_T(Rotation.from_rotvec([0, 0, a]), t)


def rx(a, t=(0, 0, 0)):
    return g.make_T(Rotation.from_rotvec([a, 0, 0]), t)


@pytest.fixture
def clock():
    return SimClock(100.0)


@pytest.fixture
def reg(clock):
    return FrameRegistry(clock=clock)


def test_chain_and_inverse_lookup(reg):
    rng = np.random.default_rng(0)
    Ts = [g.make_T(Rotation.random(random_state=rng), rng.normal(size=3)) for _ in range(4)]
    names = ["world", "base", "ee", "cam", "target"]
    for (p, c), T in zip(zip(names, names[1:]), Ts):
        reg.set(p, c, T)
    np.testing.assert_allclose(reg.lookup("world", "target"), g.compose(*Ts), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("target", "world"), g.invert(g.compose(*Ts)), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("base", "cam"), Ts[1] @ Ts[2], atol=1e-12)
    np.testing.assert_array_equal(reg.lookup("ee", "ee"), np.eye(4))
    assert reg.path("world", "target") == names
    assert reg.path("cam", "base") == ["cam", "ee", "base"]


def test_lookup_through_common_ancestor(reg):
    # world -> cam, world -> tracker -> tool: lookup(cam, tool) = inv(T_w_c) T_w_tr T_tr_tool
    A, B, C = rz(0.3, (1, 0, 0)), rx(0.5, (0, 1, 0)), rz(-0.2, (0, 0, 0.3))
    reg.set("world", "cam", A, static=True)
    reg.set("world", "tracker", B, static=True)
    reg.set("tracker", "tool", C)
    np.testing.assert_allclose(reg.lookup("cam", "tool"), g.invert(A) @ B @ C, atol=1e-12)
    assert reg.path("cam", "tool") == ["cam", "world", "tracker", "tool"]
    assert reg.frames() == ["world", "cam", "tracker", "tool"]


def test_result_is_readonly_copy(reg):
    reg.set("a", "b", rz(0.1, (1, 2, 3)))
    reg.set("b", "c", rz(0.2))
    for T in (reg.lookup("a", "b"), reg.lookup("a", "c"), reg.lookup("a", "c", stamp=100.0)):
        with pytest.raises(ValueError):
            T[0, 3] = 99.0
        T.flags.writeable = True        # allowed: it is the caller's own copy
        T[0, 3] = 99.0
    np.testing.assert_allclose(reg.lookup("a", "b"), rz(0.1, (1, 2, 3)))
    np.testing.assert_allclose(reg.lookup("a", "c"), rz(0.1, (1, 2, 3)) @ rz(0.2))
    # mutating the array passed to set does not change the stored edge either
    M = rz(0.5)
    reg.set("c", "d", M)
    M[0, 3] = 5.0
    np.testing.assert_allclose(reg.lookup("c", "d"), rz(0.5))
    assert reg.lookup("a", "c").dtype == np.float64


def test_update_invalidates_cached_chain(reg):
    reg.set("a", "b", rz(0.1))
    reg.set("b", "c", rz(0.2))
    reg.set("c", "d", rz(0.3))
    reg.set("x", "y", rz(1.0))
    np.testing.assert_allclose(reg.lookup("a", "d"), rz(0.6), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("d", "a"), rz(-0.6), atol=1e-12)
    reg.set("b", "c", rz(0.5))
    np.testing.assert_allclose(reg.lookup("a", "d"), rz(0.9), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("d", "a"), rz(-0.9), atol=1e-12)
    reg.set("x", "y", rz(2.0))          # an unrelated edge
    np.testing.assert_allclose(reg.lookup("a", "d"), rz(0.9), atol=1e-12)


def test_second_parent_error_names_both_paths(reg):
    reg.set("world", "base", rz(0.1))
    reg.set("base", "ee", rz(0.1))
    reg.set("cam", "marker", rz(0.1))
    with pytest.raises(FrameError) as e:
        reg.set("marker", "ee", rz(0.2))
    msg = str(e.value)
    assert "world -> base -> ee" in msg and "cam -> marker -> ee" in msg and "remove('base', 'ee')" in msg
    # nothing changed
    assert reg.parent("ee") == "base" and len(reg.edges()) == 3


def test_loop_error_names_both_paths(reg):
    reg.set("a", "b", rz(0.1))
    reg.set("b", "c", rz(0.1))
    with pytest.raises(FrameError) as e:
        reg.set("c", "a", rz(0.1))
    assert "a -> b -> c" in str(e.value) and "c -> a" in str(e.value)
    with pytest.raises(FrameError, match="two different"):
        reg.set("a", "a", np.eye(4))


def test_set_many_checks_the_batch_as_a_whole(reg):
    with pytest.raises(FrameError, match="loop"):
        reg.set_many([("a", "b", np.eye(4)), ("b", "a", np.eye(4))])
    assert reg.edges() == []
    reg.set_many([("a", "b", rz(0.1)), ("b", "c", rz(0.2))], stamp=5.0)
    np.testing.assert_allclose(reg.lookup("a", "c"), rz(0.3), atol=1e-12)
    assert [e.stamp for e in reg.edges()] == [5.0, 5.0]


def test_reparent_by_removing(reg):
    reg.set("a", "b", rz(0.1))
    reg.set("a", "c", rz(0.2))
    reg.lookup("b", "c")
    reg.remove("a", "c")
    with pytest.raises(NoPathError):
        reg.lookup("b", "c")
    reg.set("b", "c", rz(0.7))
    np.testing.assert_allclose(reg.lookup("a", "c"), rz(0.8), atol=1e-12)
    with pytest.raises(FrameError, match="no edge a -> c"):
        reg.remove("a", "c")


def test_bad_transform_refused(reg):
    with pytest.raises(FrameError, match="T_a_b.*orthonormal"):
        reg.set("a", "b", np.diag([2.0, 2, 2, 1]))
    with pytest.raises(FrameError, match="NaN"):
        reg.set("a", "b", np.full((4, 4), np.nan))
    with pytest.raises(FrameError, match="reflection"):
        reg.set("a", "b", np.diag([1.0, -1, 1, 1]))
    with pytest.raises(FrameError, match="name"):
        reg.set("", "b", np.eye(4))
    with pytest.raises(FrameError, match="stamp"):
        reg.set("a", "b", np.eye(4), stamp=float("nan"))
    assert reg.frames() == []


def test_static_dynamic_kind_cannot_change(reg):
    reg.set("a", "b", np.eye(4), static=True)
    with pytest.raises(FrameError, match="static.*remove"):
        reg.set("a", "b", np.eye(4))


def test_no_path_error_names_both_trees(reg):
    reg.set("world", "base", np.eye(4))
    reg.set("cam", "marker", np.eye(4))
    with pytest.raises(NoPathError) as e:
        reg.lookup("base", "marker")
    msg = str(e.value)
    assert "rooted at 'world'" in msg and "rooted at 'cam'" in msg
    with pytest.raises(NoPathError, match="did you mean 'marker'"):
        reg.lookup("world", "markr")
    assert not reg.can_lookup("base", "marker")
    assert reg.can_lookup("world", "base")


def test_edges_info(reg, clock):
    reg.set("a", "b", np.eye(4), static=True, source="calib", meta={"rms_mm": 0.2})
    clock.advance(1.0)
    reg.set("b", "c", np.eye(4), source="tracker")
    reg.set("b", "c", np.eye(4), stamp=100.5)       # older sample: latest stays at 101
    (ab, bc) = reg.edges()
    assert ab == EdgeInfo("a", "b", True, "calib", 100.0, ab.meta) and ab.meta["rms_mm"] == 0.2
    assert (bc.parent, bc.child, bc.static, bc.source, bc.stamp) == ("b", "c", False, "tracker", 101.0)


# ---------------------------------------------------------------------------------------------- time

def test_interpolation_matches_closed_form(reg):
    # rotation about z at 0.5 rad/s and translation along x at 2 m/s, sampled every 0.1 s
    for k in range(11):
        t = 10.0 + 0.1 * k
        reg.set("w", "tool", rz(0.5 * (t - 10), (2 * (t - 10), 0, 0)), stamp=t)
    for t in (10.0, 10.05, 10.333, 10.9999, 11.0):
        expected = rz(0.5 * (t - 10), (2 * (t - 10), 0, 0))
        np.testing.assert_allclose(reg.lookup("w", "tool", stamp=t), expected, atol=1e-12)
        np.testing.assert_allclose(reg.lookup("tool", "w", stamp=t), g.invert(expected), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("w", "tool"), rz(0.5, (2, 0, 0)), atol=1e-12)


def test_interpolation_per_edge_with_static_edges_ignoring_stamp(reg):
    S = rx(0.4, (0, 0, 1))
    reg.set("w", "base", S, static=True)                  # set at t=100, still valid at t=0
    reg.set("base", "arm", rz(0.0), stamp=0.0)
    reg.set("base", "arm", rz(1.0), stamp=1.0)
    reg.set("arm", "tip", rz(0.0, (0, 0, 0)), stamp=0.5)
    reg.set("arm", "tip", rz(0.0, (1, 0, 0)), stamp=0.7)
    T = reg.lookup("w", "tip", stamp=0.6)
    np.testing.assert_allclose(T, S @ rz(0.6) @ rz(0.0, (0.5, 0, 0)), atol=1e-12)
    # 0.2 lies in arm's history but before tip's: extrapolation error naming the tip edge
    with pytest.raises(ExtrapolationError) as e:
        reg.lookup("w", "tip", stamp=0.2)
    assert "arm -> tip" in str(e.value) and "0.300 s before its oldest" in str(e.value)
    with pytest.raises(ExtrapolationError, match="after its newest"):
        reg.lookup("w", "tip", stamp=1.5)
    assert reg.can_lookup("w", "base", stamp=-1e6)          # static only: any stamp


def test_history_is_bounded(clock):
    reg = FrameRegistry(history=2.0, clock=clock)
    for k in range(1000):
        reg.set("a", "b", rz(0.001 * k), stamp=0.01 * k)
    stamps, Ts = reg.history_of("a", "b")
    assert stamps[0] == pytest.approx(9.99 - 2.0, abs=0.011) and stamps[-1] == pytest.approx(9.99)
    assert len(stamps) == len(Ts) <= 201
    np.testing.assert_allclose(reg.lookup("a", "b", stamp=8.0), rz(0.8), atol=1e-12)
    with pytest.raises(ExtrapolationError, match="history"):
        reg.lookup("a", "b", stamp=7.9)
    with pytest.raises(FrameError, match="older than the edge's history"):
        reg.set("a", "b", np.eye(4), stamp=1.0)


def test_out_of_order_samples_are_sorted(reg):
    for t in (0.0, 2.0, 1.0, 3.0):
        reg.set("a", "b", rz(0.1 * t), stamp=t)
    np.testing.assert_allclose(reg.lookup("a", "b", stamp=1.5), rz(0.15), atol=1e-12)
    np.testing.assert_allclose(reg.lookup("a", "b"), rz(0.3), atol=1e-12)
    reg.set("a", "b", rz(0.9), stamp=2.0)                 # same stamp replaces
    np.testing.assert_allclose(reg.lookup("a", "b", stamp=2.0), rz(0.9), atol=1e-12)


def test_default_stamp_comes_from_clock(reg, clock):
    reg.set("a", "b", rz(0.0))
    clock.advance(0.5)
    reg.set("a", "b", rz(1.0))
    assert reg.edges()[0].stamp == 100.5
    np.testing.assert_allclose(reg.lookup("a", "b", stamp=100.25), rz(0.5), atol=1e-12)


def test_staleness_latest(reg, clock):
    reg.set("w", "cam", np.eye(4), static=True)
    reg.set("cam", "tool", np.eye(4), source="ndi")
    reg.set("tool", "tip", np.eye(4), static=True)
    clock.advance(0.2)
    reg.lookup("w", "tip", max_age=0.25)
    clock.advance(0.1)
    with pytest.raises(StaleTransformError) as e:
        reg.lookup("w", "tip", max_age=0.25)
    msg = str(e.value)
    assert "cam -> tool" in msg and "0.300 s old" in msg and "ndi" in msg
    assert not reg.can_lookup("w", "tip", max_age=0.25)
    clock.advance(100.0)
    reg.lookup("w", "cam", max_age=0.0)                    # static edges never go stale
    reg.set("cam", "tool", np.eye(4))
    reg.lookup("w", "tip", max_age=0.25)


def test_staleness_at_stamp(reg):
    reg.set("a", "b", np.eye(4), stamp=0.0)
    reg.set("a", "b", np.eye(4), stamp=1.0)
    reg.lookup("a", "b", stamp=0.05, max_age=0.1)
    with pytest.raises(StaleTransformError, match=r"a -> b.*0\.400 s away"):
        reg.lookup("a", "b", stamp=0.6, max_age=0.1)


def test_history_must_be_positive():
    with pytest.raises(FrameError):
        FrameRegistry(history=0)


def test_subscriptions(reg, caplog):
    seen, removed = [], []
    unsub = reg.subscribe(lambda info, T: seen.append((info, T)), on_remove=removed.append)
    reg.subscribe(lambda info, T: 1 / 0)                 # a broken subscriber is logged, not raised
    reg.set("a", "b", rz(0.3), source="x", stamp=1.0)
    assert len(seen) == 1
    info, T = seen[0]
    assert (info.parent, info.child, info.source, info.stamp, info.static) == ("a", "b", "x", 1.0, False)
    np.testing.assert_allclose(T, rz(0.3))
    with pytest.raises(ValueError):
        T[0, 0] = 2.0
    reg.set("a", "b", rz(0.4), source="x", stamp=2.0)
    assert len(seen) == 2
    failures = [r for r in caplog.records if "subscriber" in r.getMessage()]
    assert len(failures) == 1 and "ZeroDivisionError" in (failures[0].exc_text or "")  # logged once, not per set
    reg.remove("a", "b")
    assert removed[0].child == "b"
    unsub()
    reg.set("a", "b", rz(0.3))
    assert len(seen) == 2


def test_latest_is_exactly_what_was_set(reg):
    T = g.make_T(Rotation.from_rotvec([0.3, -1.2, 2.9]), [0.1, -0.2, 0.3])
    reg.set("a", "b", T, stamp=1.0)
    reg.set("a", "b", rz(0.1), stamp=0.5)                 # older sample does not change the latest
    np.testing.assert_array_equal(reg.lookup("a", "b"), T)
    np.testing.assert_array_equal(reg.lookup("a", "b", stamp=1.0), T)


def test_interpolation_near_half_turn_takes_short_arc(reg):
    reg.set("a", "b", rz(np.radians(175)), stamp=0.0)
    reg.set("a", "b", rz(np.radians(-175)), stamp=1.0)    # 10 degrees apart across +-180
    assert g.rotation_error_deg(reg.lookup("a", "b", stamp=0.5), rz(np.pi)) < 1e-9
    assert g.rotation_error_deg(reg.lookup("a", "b", stamp=0.25), rz(np.radians(177.5))) < 1e-9


def test_set_many_is_all_or_nothing(reg):
    reg.set("a", "b", rz(0.1), stamp=100.0)
    with pytest.raises(FrameError, match="T_b_c"):
        reg.set_many([("a", "b", rz(0.2)), ("b", "c", np.diag([1.0, 1, -1, 1]))], stamp=101.0)
    with pytest.raises(FrameError, match="older than the edge's history"):
        reg.set_many([("x", "y", rz(0.2)), ("a", "b", rz(0.2))], stamp=50.0)
    assert [(e.parent, e.child) for e in reg.edges()] == [("a", "b")]
    np.testing.assert_allclose(reg.lookup("a", "b"), rz(0.1))


def test_bad_max_age_and_stamp_arguments(reg):
    reg.set("a", "b", np.eye(4))
    with pytest.raises(FrameError, match="max_age"):
        reg.lookup("a", "b", max_age=-1.0)
    with pytest.raises(FrameError, match="max_age"):
        reg.lookup("a", "b", max_age=float("nan"))
    with pytest.raises(FrameError, match="stamp"):
        reg.lookup("a", "b", stamp="now")


def test_default_clock_is_monotonic():
    import time
    reg = FrameRegistry()
    before = time.monotonic()
    reg.set("a", "b", np.eye(4))
    assert before <= reg.edges()[0].stamp <= time.monotonic()
    reg.lookup("a", "b", max_age=5.0)


def test_roots_and_parents(reg):
    reg.set("world", "base", np.eye(4))
    reg.set("base", "ee", np.eye(4))
    assert reg.parent("ee") == "base" and reg.parent("world") is None
    assert reg.root("ee") == "world"
    with pytest.raises(NoPathError, match="unknown frame"):
        reg.parent("nope")


def test_format_tree(reg, clock):
    reg.set("world", "base", np.eye(4), static=True, source="calib")
    reg.set("base", "ee", np.eye(4), stamp=99.0, source="robot")
    reg.set("cam", "marker", np.eye(4))
    assert reg.format_tree().splitlines() == [
        "world", "  base  (static, calib)", "    ee  (dynamic, 1 samples, 1.000 s old, robot)",
        "cam", "  marker  (dynamic, 1 samples, 0.000 s old)"]
