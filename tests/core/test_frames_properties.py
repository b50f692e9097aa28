"""Hypothesis properties of the registry: chains compose like geometry.compose, inverses, interpolation
endpoints and midpoints agree with geometry.interpolate.  Derandomized so every run checks the same cases."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from surgapp import geometry as g
from surgapp.frames import FrameRegistry

PROPS = settings(derandomize=True, database=None, max_examples=40, deadline=None)

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
vecs = st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3)
poses = st.builds(lambda q, t: g.T_from_quat_t(q, t), quats, vecs)


@st.composite
def trees(draw):
    """A random tree of 2..8 frames: frame i > 0 hangs under a random earlier frame."""
    n = draw(st.integers(2, 8))
    parents = [None] + [draw(st.integers(0, i - 1)) for i in range(1, n)]
    Ts = [None] + [draw(poses) for _ in range(1, n)]
    return parents, Ts


def root_T(parents, Ts, i):
    """T_root_i by walking up: the independent oracle for registry lookups."""
    T = np.eye(4)
    while parents[i] is not None:
        T = Ts[i] @ T
        i = parents[i]
    return T


@PROPS
@given(trees(), st.data())
def test_prop_lookup_equals_composed_chain(tree, data):
    parents, Ts = tree
    reg = FrameRegistry(clock=lambda: 0.0)
    for i in range(1, len(parents)):
        reg.set(f"f{parents[i]}", f"f{i}", Ts[i], static=data.draw(st.booleans()))
    a = data.draw(st.integers(0, len(parents) - 1))
    b = data.draw(st.integers(0, len(parents) - 1))
    expected = g.invert(root_T(parents, Ts, a)) @ root_T(parents, Ts, b)
    T_ab = reg.lookup(f"f{a}", f"f{b}")
    np.testing.assert_allclose(T_ab, expected, atol=1e-9)
    np.testing.assert_allclose(T_ab @ reg.lookup(f"f{b}", f"f{a}"), np.eye(4), atol=1e-9)
    path = reg.path(f"f{a}", f"f{b}")
    assert path[0] == f"f{a}" and path[-1] == f"f{b}" and len(set(path)) == len(path)
    # composing lookups along the path gives the same transform
    np.testing.assert_allclose(g.compose(*[reg.lookup(x, y) for x, y in zip(path, path[1:])]), T_ab, atol=1e-9)


@PROPS
@given(st.lists(st.tuples(poses, poses), min_size=1, max_size=4), st.floats(0.0, 1.0), st.booleans())
def test_prop_interpolation_through_a_chain(pairs, alpha, backwards):
    """Each edge has samples at t=0 and t=1; at any t the chain equals the product of geometry.interpolate."""
    reg = FrameRegistry(clock=lambda: 0.0)
    names = [f"f{i}" for i in range(len(pairs) + 1)]
    for (p, c), (T0, T1) in zip(zip(names, names[1:]), pairs):
        reg.set(p, c, T0, stamp=0.0)
        reg.set(p, c, T1, stamp=1.0)
    target, source = (names[-1], names[0]) if backwards else (names[0], names[-1])

    def oracle(a):
        T = g.compose(*[g.interpolate(T0, T1, a) for T0, T1 in pairs])
        return g.invert(T) if backwards else T

    for a in (0.0, 1.0, 0.5, alpha):
        np.testing.assert_allclose(reg.lookup(target, source, stamp=a), oracle(a), atol=1e-8)
    # endpoints are exactly the stored samples
    np.testing.assert_allclose(reg.lookup(names[0], names[1], stamp=0.0), pairs[0][0], atol=0)
    np.testing.assert_allclose(reg.lookup(names[0], names[1], stamp=1.0), pairs[0][1], atol=0)


@PROPS
@given(poses, poses)
def test_prop_midpoint_is_equidistant(T0, T1):
    reg = FrameRegistry(clock=lambda: 0.0)
    reg.set("a", "b", T0, stamp=10.0)
    reg.set("a", "b", T1, stamp=12.0)
    M = reg.lookup("a", "b", stamp=11.0)
    total = g.rotation_error_deg(T0, T1)
    assert abs(g.rotation_error_deg(T0, M) - total / 2) < 1e-5
    assert abs(g.rotation_error_deg(M, T1) - total / 2) < 1e-5
    np.testing.assert_allclose(M[:3, 3], (T0[:3, 3] + T1[:3, 3]) / 2, atol=1e-12)


@PROPS
@given(quats)
def test_prop_quat_from_R_matches_scipy(q):
    R = Rotation.from_quat(q)
    ours = np.array(g.quat_from_R(R.as_matrix()))
    ref = R.as_quat()
    assert min(np.abs(ours - ref).max(), np.abs(ours + ref).max()) < 1e-12
    np.testing.assert_allclose(g.R_from_quat(ours), R.as_matrix(), atol=1e-12)
