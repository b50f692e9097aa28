"""The shared frame/transform registry: every pose in surgapp lives here (issue 2, section 3).

Convention: ``T_a_b`` maps coordinates in frame b into frame a; ``lookup("a", "b")`` returns ``T_a_b``.
SI units (m, rad, s).  The frames form a forest as in ROS tf2: each frame has at most one parent, edges are
static (calibrations, never stale, stamps ignored) or dynamic (a bounded, time-sorted history per edge).

Speed, by design: the edge chain between two frames is cached until the tree changes; the composed latest
transform is cached per (target, source) and dropped only when an edge on its chain changes; stamped
lookups bisect each edge's stamp list and slerp its two bracketing quaternions on Python floats.

Thread safety: one re-entrant lock guards all state; stored arrays are never mutated after insertion, so
interpolation runs outside the lock; subscribers are called outside it, in the thread that called ``set``.

API: FrameRegistry(history=10.0, clock=time.monotonic)
  .set(parent, child, T, *, stamp=None, static=False, source="", meta=None); .set_many([(p, c, T)], ...)
  .lookup(target, source, *, stamp=None, max_age=None) -> 4x4 float64 (a fresh read-only copy)
  .can_lookup(...) -> bool; .frames(); .edges() -> [EdgeInfo]; .path(target, source); .parent(f); .root(f)
  .remove(parent, child); .history_of(parent, child); .format_tree()
  .subscribe(fn(EdgeInfo, T), *, on_remove=None) -> unsubscribe
  .save(path, *, overwrite=False, note=""); FrameRegistry.load(path); .load_static(path, replace=False)
Errors: FrameError (a ValueError) > NoPathError, ExtrapolationError, StaleTransformError, FrameFileError.
"""

from __future__ import annotations

import bisect
import datetime as _dt
import difflib
import json
import logging
import math
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from surgapp.results.fileio import atomic_write_text, strict_json_dumps
from surgapp.geometry import FrameError, invert, quat_from_R, validate_T
from surgapp.validation import json_loads

__all__ = ["FrameRegistry", "EdgeInfo", "FrameError", "NoPathError", "ExtrapolationError",
           "StaleTransformError", "FrameFileError", "FILE_FORMAT"]

log = logging.getLogger(__name__)

FILE_FORMAT = "surgapp-frames"
FILE_VERSION = 1
_IDENTITY = np.eye(4)
_IDENTITY.flags.writeable = False


class NoPathError(FrameError):
    """The two frames are in different trees (or one is unknown): no chain of edges connects them."""


class ExtrapolationError(FrameError):
    """A stamped lookup asked for a time outside a dynamic edge's history."""


class StaleTransformError(FrameError):
    """A dynamic edge on the chain is older than the lookup's ``max_age``."""


class FrameFileError(FrameError):
    """A frames file cannot be read: missing, not JSON, wrong format, or holding invalid transforms."""


@dataclass(frozen=True)
class EdgeInfo:
    """What is known about one edge ``parent -> child`` (it stores ``T_parent_child``)."""

    parent: str
    child: str
    static: bool
    source: str
    stamp: float
    meta: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


class _Edge:
    """One edge's state.  Arrays stored here are read-only and replaced, never mutated."""

    __slots__ = ("parent", "child", "static", "source", "meta", "created", "T", "T_inv", "stamp",
                 "stamps", "samples", "lo")

    def __init__(self, parent: str, child: str, static: bool) -> None:
        self.parent, self.child, self.static = parent, child, static
        self.source = ""
        self.meta: Mapping[str, Any] = MappingProxyType({})
        self.created = 0.0          # wall-clock time of the last set (for saved calibrations)
        self.T = _IDENTITY
        self.T_inv: np.ndarray | None = _IDENTITY   # computed on first use by an inverted chain step
        self.stamp = -math.inf
        self.stamps: list[float] = []    # dynamic: sorted; live window is stamps[lo:]
        self.samples: list[tuple[np.ndarray, tuple, tuple]] = []  # (T, quat xyzw, translation)
        self.lo = 0

    @property
    def key(self) -> tuple[str, str]:
        return self.parent, self.child

    def info(self) -> EdgeInfo:
        return EdgeInfo(self.parent, self.child, self.static, self.source, self.stamp, self.meta)

    def label(self) -> str:
        return f"{self.parent} -> {self.child}"

    def inverse(self) -> np.ndarray:
        if self.T_inv is None:
            self.T_inv = _readonly(invert(self.T))
        return self.T_inv


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _check_name(name: Any, what: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise FrameError(f"{what} frame name must be a non-empty string, got {name!r}")
    return name


def _check_stamp(stamp: Any, what: str = "stamp") -> float:
    try:
        s = float(stamp)
    except (TypeError, ValueError):
        raise FrameError(f"{what} must be a number of seconds on the registry clock, got {stamp!r}") from None
    if not math.isfinite(s):
        raise FrameError(f"{what} must be finite, got {s}")
    return s


def _utc(ts: float) -> str:
    return _dt.datetime.fromtimestamp(ts, _dt.timezone.utc).isoformat(timespec="milliseconds")


class FrameRegistry:
    """Holds every pose of a session as a forest of frames; see the module docstring for the rules.

    ``history``: seconds of samples kept per dynamic edge, counted back from its newest sample.
    ``clock``: the time source for ``set(stamp=None)`` and for ``max_age`` (a ``SimClock`` in simulation).
    """

    def __init__(self, history: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        history = _check_stamp(history, "history")
        if history <= 0:
            raise FrameError(f"history must be a positive number of seconds, got {history}")
        if not callable(clock):
            raise FrameError(f"clock must be callable returning seconds, got {clock!r}")
        self._history = history
        self._clock = clock
        self._lock = threading.RLock()
        self._sub_errors: set[tuple[int, str]] = set()
        self._frames: dict[str, None] = {}              # insertion-ordered set
        self._parent: dict[str, str] = {}
        self._edges: dict[tuple[str, str], _Edge] = {}
        self._chains: dict[tuple[str, str], tuple[tuple[tuple[_Edge, bool], ...], tuple[str, ...]]] = {}
        # (target, source) -> (T, oldest dynamic stamp, its edge), or None once an edge of its chain changed
        self._latest: dict[tuple[str, str], tuple[np.ndarray, float, _Edge | None] | None] = {}
        self._deps: dict[tuple[str, str], set[tuple[str, str]]] = {}
        self._subs: list[tuple[Callable, Callable | None]] = []

    # ------------------------------------------------------------------------------------------- props

    @property
    def history(self) -> float:
        return self._history

    @property
    def clock(self) -> Callable[[], float]:
        return self._clock

    def now(self) -> float:
        """The registry clock's current time (s)."""
        return float(self._clock())

    # -------------------------------------------------------------------------------------------- write

    def set(self, parent: str, child: str, T, *, stamp: float | None = None, static: bool = False,
            source: str = "", meta: Mapping[str, Any] | None = None) -> None:
        """Store ``T_parent_child``.  Frames appear on first mention.

        A frame gets at most one parent and loops are refused (``FrameError`` naming both paths);
        ``remove`` an edge first to re-parent.  A non-rigid or non-finite ``T`` raises ``FrameError``.
        Dynamic edges keep every sample of the last ``history`` seconds; a sample older than the newest
        is inserted in time order.  ``stamp`` defaults to ``clock()``; static edges ignore it for lookups.
        ``meta`` (JSON-able: residual/RMS, method...) is kept with the edge and saved with static edges.
        """
        for info, Tro in self._set_locked([(parent, child, T)], stamp, static, source, meta):
            if info is not None:
                self._notify(info, Tro)

    def set_many(self, edges: Iterable[tuple[str, str, Any]], *, stamp: float | None = None,
                 static: bool = False, source: str = "", meta: Mapping[str, Any] | None = None
                 ) -> None:
        """Set several edges ``(parent, child, T)`` at one stamp atomically: readers see all or none."""
        for info, Tro in self._set_locked(list(edges), stamp, static, source, meta):
            if info is not None:
                self._notify(info, Tro)

    def _set_locked(self, items: list, stamp, static: bool, source: str, meta) -> list:
        static = bool(static)
        checked = []
        for parent, child, T in items:
            _check_name(parent, "parent")
            _check_name(child, "child")
            if parent == child:
                raise FrameError(f"an edge needs two different frames, got {parent!r} -> {child!r}")
            Tv = _readonly(validate_T(T, f"T_{parent}_{child}"))
            checked.append((parent, child, Tv))
        meta_ro = MappingProxyType(dict(meta)) if meta is not None else None
        out = []
        with self._lock:
            s = self.now() if stamp is None else _check_stamp(stamp)
            self._check_topology([(p, c) for p, c, _ in checked], static)
            if not static:
                for parent, child, _ in checked:
                    self._check_in_window(self._edges.get((parent, child)), s)
            for parent, child, Tv in checked:
                edge = self._edges.get((parent, child))
                if edge is None:
                    edge = self._add_edge(parent, child, static)
                if source:
                    edge.source = str(source)
                if meta_ro is not None:
                    edge.meta = meta_ro
                edge.created = time.time()
                if static:
                    self._store_static(edge, Tv, s)
                else:
                    self._store_sample(edge, Tv, s)
                out.append((edge.info() if self._subs else None, Tv))   # infos only when someone listens
        return out

    def _check_topology(self, pairs: list[tuple[str, str]], static: bool) -> None:
        """Refuse, before any change, edges that change an edge's kind, give a frame a second parent or
        close a loop — checked in order, as if the earlier ones of the batch were already added."""
        parents = None                                  # copied only if the batch adds an edge
        for parent, child in pairs:
            edge = self._edges.get((parent, child))
            if edge is not None:
                if edge.static != static:
                    kind = "static" if edge.static else "dynamic"
                    raise FrameError(f"edge {parent} -> {child} is {kind}; it cannot be set as "
                                     f"{'static' if static else 'dynamic'}: remove({parent!r}, {child!r}) first")
                continue
            if parents is None:
                parents = dict(self._parent)
            old = parents.get(child)
            if old == parent:
                continue
            if old is not None:
                raise FrameError(
                    f"frame {child!r} already has parent {old!r} (path "
                    f"{' -> '.join(_root_path(parents, child))}); the new edge would give it a second parent "
                    f"{parent!r} (path {' -> '.join(_root_path(parents, parent) + [child])}). A frame has one "
                    f"parent: remove({old!r}, {child!r}) first to re-parent it, or store the edge the other "
                    f"way round")
            up = _root_path(parents, parent)
            if child in up:
                loop = up[up.index(child):]
                raise FrameError(
                    f"edge {parent} -> {child} would close a loop: {child!r} is already an ancestor of "
                    f"{parent!r} (path {' -> '.join(loop)}), and the new edge adds {parent} -> {child}. "
                    f"The frames form a tree: remove one edge of the loop first")
            parents[child] = parent

    def _add_edge(self, parent: str, child: str, static: bool) -> _Edge:
        edge = _Edge(parent, child, static)
        self._frames.setdefault(parent)
        self._frames.setdefault(child)
        self._parent[child] = parent
        self._edges[edge.key] = edge
        self._topology_changed()
        return edge

    def _store_static(self, edge: _Edge, T: np.ndarray, stamp: float) -> None:
        edge.T, edge.T_inv, edge.stamp = T, None, stamp
        self._invalidate(edge.key)

    def _store_sample(self, edge: _Edge, T: np.ndarray, stamp: float) -> None:
        sample = (T, quat_from_R(T), tuple(T[:3, 3].tolist()))
        stamps, samples = edge.stamps, edge.samples
        if not stamps or stamp > stamps[-1]:
            stamps.append(stamp)
            samples.append(sample)
        else:
            i = bisect.bisect_left(stamps, stamp, edge.lo)
            if i < len(stamps) and stamps[i] == stamp:
                samples[i] = sample
            else:
                stamps.insert(i, stamp)
                samples.insert(i, sample)
            if i != len(stamps) - 1:
                return                               # older sample: the latest transform is unchanged
        edge.T, edge.T_inv, edge.stamp = T, None, stamp
        self._prune(edge)
        self._invalidate(edge.key)

    def _check_in_window(self, edge: _Edge | None, stamp: float) -> None:
        if edge is not None and edge.stamps and stamp < edge.stamps[-1] - self._history:
            raise FrameError(
                f"sample of {edge.label()} at t={stamp:.6f} is older than the edge's history window "
                f"({self._history:g} s before its newest sample at t={edge.stamps[-1]:.6f}); it cannot be "
                f"stored — check the source's clock or raise FrameRegistry(history=...)")

    def _prune(self, edge: _Edge) -> None:
        cutoff = edge.stamps[-1] - self._history
        lo = bisect.bisect_left(edge.stamps, cutoff, edge.lo)
        edge.lo = min(lo, len(edge.stamps) - 1)
        if edge.lo > 64 and 2 * edge.lo > len(edge.stamps):
            del edge.stamps[:edge.lo]
            del edge.samples[:edge.lo]
            edge.lo = 0

    def remove(self, parent: str, child: str) -> None:
        """Delete the edge ``parent -> child`` (both frames stay known); the way to re-parent a frame."""
        with self._lock:
            edge = self._edges.pop((parent, child), None)
            if edge is None:
                have = self._parent.get(child)
                hint = f"; {child!r} has parent {have!r}" if have is not None else ""
                raise FrameError(f"no edge {parent} -> {child} to remove{hint}")
            del self._parent[child]
            self._topology_changed()
            subs = list(self._subs)
        info = edge.info()
        for _, on_remove in subs:
            if on_remove is not None:
                self._call(on_remove, info)

    def _topology_changed(self) -> None:
        self._chains.clear()
        self._latest.clear()
        self._deps.clear()

    def _invalidate(self, key: tuple[str, str]) -> None:
        dep = self._deps.get(key)
        if dep:
            latest = self._latest
            for pair in dep:
                latest[pair] = None

    # --------------------------------------------------------------------------------------------- read

    def lookup(self, target: str, source: str, *, stamp: float | None = None,
               max_age: float | None = None) -> np.ndarray:
        """``T_target_source`` as a fresh read-only 4x4 float64 array.

        ``stamp=None``: the latest sample of each edge.  With a stamp, each dynamic edge is interpolated
        between its bracketing samples (``ExtrapolationError`` outside its history); static edges ignore
        stamps.  ``max_age`` (s): ``StaleTransformError`` if a dynamic edge's data is older — for latest
        lookups the age is ``clock() - newest stamp``, for stamped ones the distance from the stamp to the
        edge's nearest sample.  Frames in different trees raise ``NoPathError``.
        """
        if max_age is not None and not max_age >= 0:
            raise FrameError(f"max_age must be a non-negative number of seconds, got {max_age!r}")
        if stamp is None:
            with self._lock:
                hit = self._latest.get((target, source))
                if hit is None:
                    hit = self._compose_latest(target, source, (target, source) not in self._latest)
            T, oldest, oldest_edge = hit
            if max_age is not None and oldest_edge is not None:
                age = self.now() - oldest
                if age > max_age:
                    raise self._stale(target, source, oldest_edge, age, max_age)
            out = T.copy()
        else:
            out = self._lookup_at(target, source, _check_stamp(stamp), max_age)
        out.flags.writeable = False
        return out

    def can_lookup(self, target: str, source: str, *, stamp: float | None = None,
                   max_age: float | None = None) -> bool:
        """Whether ``lookup`` with the same arguments would succeed."""
        try:
            self.lookup(target, source, stamp=stamp, max_age=max_age)
        except FrameError:
            return False
        return True

    def path(self, target: str, source: str) -> list[str]:
        """Frames from ``target`` to ``source`` along the tree, both included (the composition order)."""
        with self._lock:
            return list(self._chain(target, source)[1])

    def frames(self) -> list[str]:
        """All known frames, in order of first mention."""
        with self._lock:
            return list(self._frames)

    def edges(self) -> list[EdgeInfo]:
        """Every edge, in order of creation."""
        with self._lock:
            return [e.info() for e in self._edges.values()]

    def parent(self, frame: str) -> str | None:
        """The parent of ``frame`` (None for a root); unknown frames raise ``NoPathError``."""
        with self._lock:
            self._known(frame)
            return self._parent.get(frame)

    def root(self, frame: str) -> str:
        """The root of the tree that holds ``frame``."""
        with self._lock:
            self._known(frame)
            return self._root_path(frame)[0]

    def history_of(self, parent: str, child: str) -> tuple[np.ndarray, np.ndarray]:
        """The stored samples of a dynamic edge: stamps (N,) and transforms (N, 4, 4), oldest first."""
        with self._lock:
            edge = self._edges.get((parent, child))
            if edge is None:
                raise FrameError(f"no edge {parent} -> {child}")
            if edge.static:
                return np.array([edge.stamp]), edge.T[None].copy()
            return (np.array(edge.stamps[edge.lo:]),
                    np.array([s[0] for s in edge.samples[edge.lo:]]).reshape(-1, 4, 4))

    def format_tree(self) -> str:
        """The forest as indented text (kind, source and age of each edge) for logs and error reports."""
        with self._lock:
            now = self.now()
            children: dict[str, list[_Edge]] = {}
            for e in self._edges.values():
                children.setdefault(e.parent, []).append(e)
            lines: list[str] = []

            def walk(frame: str, depth: int) -> None:
                for e in children.get(frame, []):
                    what = "static" if e.static else (f"dynamic, {len(e.stamps) - e.lo} samples, "
                                                      f"{now - e.stamp:.3f} s old")
                    src = f", {e.source}" if e.source else ""
                    lines.append(f"{'  ' * depth}{e.child}  ({what}{src})")
                    walk(e.child, depth + 1)

            for f in self._frames:
                if f not in self._parent:
                    lines.append(f)
                    walk(f, 1)
            return "\n".join(lines)

    # -------------------------------------------------------------------------------------- subscribers

    def subscribe(self, fn: Callable[[EdgeInfo, np.ndarray], Any], *,
                  on_remove: Callable[[EdgeInfo], Any] | None = None) -> Callable[[], None]:
        """Call ``fn(edge_info, T_parent_child)`` after every ``set`` (in the setting thread, outside the
        lock; ``T`` is read-only); ``on_remove(edge_info)`` after ``remove``.  Returns the unsubscriber.
        Exceptions raised by a subscriber are logged and do not reach the setter."""
        entry = (fn, on_remove)
        with self._lock:
            self._subs.append(entry)

        def unsubscribe() -> None:
            with self._lock:
                if entry in self._subs:
                    self._subs.remove(entry)
        return unsubscribe

    def _notify(self, info: EdgeInfo, T: np.ndarray) -> None:
        if not self._subs:
            return
        with self._lock:
            subs = list(self._subs)
        for fn, _ in subs:
            self._call(fn, info, T)

    def _call(self, fn: Callable, *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:                     # a broken GUI/recorder hook must not kill a device
            key = (id(fn), type(exc).__name__)       # once per hook and kind: a 1 kHz tracker must not flood the log
            if key not in self._sub_errors:
                self._sub_errors.add(key)
                log.exception("frame registry subscriber %r failed (reported once)", fn)

    # --------------------------------------------------------------------------------------- internals

    def _known(self, frame: str) -> None:
        if frame not in self._frames:
            near = difflib.get_close_matches(str(frame), list(self._frames), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            known = ", ".join(self._frames) if self._frames else "none yet"
            raise NoPathError(f"unknown frame {frame!r}{hint} (known frames: {known})")

    def _root_path(self, frame: str) -> list[str]:
        return _root_path(self._parent, frame)

    def _chain(self, target: str, source: str):
        key = (target, source)
        hit = self._chains.get(key)
        if hit is not None:
            return hit
        self._known(target)
        self._known(source)
        up_t = self._root_path(target)[::-1]       # target, parent, ..., root
        up_s = self._root_path(source)[::-1]
        if up_t[-1] != up_s[-1]:
            raise NoPathError(
                f"no path between {target!r} and {source!r}: {target!r} is in the tree rooted at "
                f"{up_t[-1]!r} ({self._tree_summary(up_t[-1])}), {source!r} in the tree rooted at "
                f"{up_s[-1]!r} ({self._tree_summary(up_s[-1])}); connect the trees with set(...) — e.g. a "
                f"calibration between a frame of each")
        in_s = {f: i for i, f in enumerate(up_s)}
        i = next(i for i, f in enumerate(up_t) if f in in_s)
        j = in_s[up_t[i]]
        steps = [(self._edges[(self._parent[f], f)], True) for f in up_t[:i]]
        steps += [(self._edges[(self._parent[f], f)], False) for f in reversed(up_s[:j])]
        frames = tuple(up_t[:i + 1]) + tuple(reversed(up_s[:j]))
        hit = (tuple(steps), frames)
        self._chains[key] = hit
        return hit

    def _tree_summary(self, root: str) -> str:
        members = [f for f in self._frames if self._root_path(f)[0] == root]
        shown = ", ".join(members[:8]) + (", ..." if len(members) > 8 else "")
        return f"{len(members)} frame{'s' if len(members) != 1 else ''}: {shown}"

    def _compose_latest(self, target: str, source: str, first_time: bool):
        steps, _ = self._chain(target, source)
        T = None
        oldest, oldest_edge = math.inf, None
        for edge, inv in steps:
            M = edge.inverse() if inv else edge.T
            T = M if T is None else T.dot(M)         # ndarray.dot: the cheapest 4x4 product call
            if not edge.static and edge.stamp < oldest:
                oldest, oldest_edge = edge.stamp, edge
        if T is None:
            T = _IDENTITY
        hit = (T, oldest, oldest_edge)
        key = (target, source)
        self._latest[key] = hit
        if first_time:
            for edge, _ in steps:
                self._deps.setdefault(edge.key, set()).add(key)
        return hit

    def _stale(self, target: str, source: str, edge: _Edge, age: float, max_age: float
               ) -> StaleTransformError:
        return StaleTransformError(
            f"lookup {target} <- {source}: edge {edge.label()} (source {edge.source or 'unnamed'}) is "
            f"{age:.3f} s old, more than max_age={max_age:g} s; its device may have stopped or lost "
            f"tracking")

    def _lookup_at(self, target: str, source: str, stamp: float, max_age: float | None) -> np.ndarray:
        mats: list[np.ndarray] = []
        pending = []                                 # (inverted, q0, q1, t0, t1, alpha): computed unlocked
        with self._lock:
            steps, _ = self._chain(target, source)
            for edge, inv in steps:
                if edge.static:
                    mats.append(edge.inverse() if inv else edge.T)
                    continue
                stamps, lo, n = edge.stamps, edge.lo, len(edge.stamps)
                i = bisect.bisect_left(stamps, stamp, lo)
                exact = i < n and stamps[i] == stamp
                if not exact and (i == lo or i == n):
                    raise self._extrapolation(target, source, edge, stamp)
                if exact:
                    age = 0.0
                    mats.append(invert(edge.samples[i][0]) if inv else edge.samples[i][0])
                else:
                    s0, s1 = stamps[i - 1], stamps[i]
                    age = min(stamp - s0, s1 - stamp)
                    a, b = edge.samples[i - 1], edge.samples[i]
                    pending.append((len(mats), inv, a[1], b[1], a[2], b[2], (stamp - s0) / (s1 - s0)))
                    mats.append(_IDENTITY)
                if max_age is not None and age > max_age:
                    raise StaleTransformError(
                        f"lookup {target} <- {source} at t={stamp:.6f}: edge {edge.label()} has no sample "
                        f"within max_age={max_age:g} s of the stamp (nearest is {age:.3f} s away)")
        for k, inv, q0, q1, t0, t1, alpha in pending:
            mats[k] = _interp_T(q0, q1, t0, t1, alpha, inv)
        if not mats:
            return np.eye(4)
        T = mats[0]
        for M in mats[1:]:
            T = T.dot(M)
        return T.copy() if T is mats[0] else T

    def _extrapolation(self, target: str, source: str, edge: _Edge, stamp: float) -> ExtrapolationError:
        first, last = edge.stamps[edge.lo], edge.stamps[-1]
        n = len(edge.stamps) - edge.lo
        where = (f"{stamp - last:.3f} s after its newest sample" if stamp > last
                 else f"{first - stamp:.3f} s before its oldest sample")
        return ExtrapolationError(
            f"lookup {target} <- {source} at t={stamp:.6f}: edge {edge.label()} holds {n} sample"
            f"{'s' if n != 1 else ''} from t={first:.6f} to t={last:.6f}, the stamp is {where}. "
            f"Look up the latest pose (stamp=None), wait for newer data, or keep more history "
            f"(FrameRegistry(history=...), now {self._history:g} s)")

    # -------------------------------------------------------------------------------------- persistence

    def save(self, path: str | os.PathLike, *, overwrite: bool = False, note: str = "") -> Path:
        """Write the static edges (calibrations) to readable JSON, atomically.

        An existing file is refused (``surgapp.results.fileio.FileExistsRefused``) unless ``overwrite``; then the
        previous file is kept as ``<name>.bak``.  Each edge keeps its source, creation time and ``meta``
        (put a residual/RMS there), and the file gets a free-text ``note``.
        """
        with self._lock:
            static = [e for e in self._edges.values() if e.static]
            doc = {
                "format": FILE_FORMAT,
                "version": FILE_VERSION,
                "convention": "T_parent_child maps child coordinates into the parent frame; metres, radians",
                "saved_utc": _utc(time.time()),
                "note": str(note),
                "edges": [{"parent": e.parent, "child": e.child, "source": e.source,
                           "created_utc": _utc(e.created), "meta": dict(e.meta),
                           "T": e.T.tolist()} for e in static],
            }
        try:
            text = strict_json_dumps(doc)  # NaN in an edge's meta becomes null: the file stays JSON
        except (TypeError, ValueError) as exc:
            raise FrameError(f"cannot save frames to {path}: an edge's meta is not JSON-serialisable ({exc}); "
                             f"keep meta to numbers, strings, lists and dicts") from None
        return atomic_write_text(path, _compact_number_rows(text) + "\n", overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike, *, history: float = 10.0,
             clock: Callable[[], float] = time.monotonic) -> "FrameRegistry":
        """A new registry holding the static edges saved in ``path`` (``FrameFileError`` if malformed)."""
        reg = cls(history=history, clock=clock)
        reg.load_static(path)
        return reg

    def load_static(self, path: str | os.PathLike, *, replace: bool = False) -> list[EdgeInfo]:
        """Add the static edges saved in ``path`` to this registry, all or none.

        An edge that already exists here is refused unless ``replace``.  Errors are ``FrameFileError``
        naming the file and the problem.
        """
        path = Path(path)
        entries = _read_frames_file(path)
        with self._lock:
            for p, c, _, _, _, _ in entries:
                existing = self._edges.get((p, c))
                if existing is not None and not (replace and existing.static):
                    raise FrameFileError(f"{path}: edge {p} -> {c} is already in the registry"
                                         + ("" if existing.static else " as a dynamic edge")
                                         + ("; pass replace=True to take the file's value" if existing.static
                                            else "; remove it first"))
            try:
                self._check_topology([(p, c) for p, c, *_ in entries], static=True)
            except FrameError as exc:
                raise FrameFileError(f"{path}: {exc}") from None
            infos = []
            now = self.now()
            for p, c, T, src, meta, created in entries:
                edge = self._edges.get((p, c)) or self._add_edge(p, c, True)
                edge.source, edge.meta, edge.created = src, MappingProxyType(meta), created
                self._store_static(edge, T, now)
                infos.append((edge.info(), T))
        for info, T in infos:
            self._notify(info, T)
        return [i for i, _ in infos]


def _root_path(parents: Mapping[str, str], frame: str) -> list[str]:
    """``[root, ..., frame]`` following ``parents``."""
    up = [frame]
    p = parents.get(frame)
    while p is not None:
        up.append(p)
        p = parents.get(p)
    up.reverse()
    return up


def _interp_T(q0: tuple, q1: tuple, t0: tuple, t1: tuple, a: float, inverse: bool) -> np.ndarray:
    """4x4 at fraction ``a`` between two samples: shortest-arc quaternion slerp, linear translation.

    Hand-rolled on Python floats: scipy's ``Slerp`` must be rebuilt per sample pair (~100 us) and numpy's
    per-call overhead on 4-vectors exceeds the arithmetic.  ``inverse`` returns the inverted transform.
    """
    x0, y0, z0, w0 = q0
    x1, y1, z1, w1 = q1
    d = x0 * x1 + y0 * y1 + z0 * z1 + w0 * w1
    if d < 0.0:
        x1, y1, z1, w1, d = -x1, -y1, -z1, -w1, -d
    if d > 0.9999999:                                # sin(theta) ~ 0: lerp is exact to 1e-14
        k0, k1 = 1.0 - a, a
    else:
        th = math.acos(d)
        s = math.sin(th)
        k0, k1 = math.sin((1.0 - a) * th) / s, math.sin(a * th) / s
    x, y, z, w = k0 * x0 + k1 * x1, k0 * y0 + k1 * y1, k0 * z0 + k1 * z1, k0 * w0 + k1 * w1
    n = 2.0 / (x * x + y * y + z * z + w * w)
    xx, yy, zz, xy, xz, yz = x * x * n, y * y * n, z * z * n, x * y * n, x * z * n, y * z * n
    wx, wy, wz = w * x * n, w * y * n, w * z * n
    r00, r01, r02 = 1.0 - yy - zz, xy - wz, xz + wy
    r10, r11, r12 = xy + wz, 1.0 - xx - zz, yz - wx
    r20, r21, r22 = xz - wy, yz + wx, 1.0 - xx - yy
    b = 1.0 - a
    tx, ty, tz = b * t0[0] + a * t1[0], b * t0[1] + a * t1[1], b * t0[2] + a * t1[2]
    if inverse:
        flat = (r00, r10, r20, -(r00 * tx + r10 * ty + r20 * tz),
                r01, r11, r21, -(r01 * tx + r11 * ty + r21 * tz),
                r02, r12, r22, -(r02 * tx + r12 * ty + r22 * tz), 0.0, 0.0, 0.0, 1.0)
    else:
        flat = (r00, r01, r02, tx, r10, r11, r12, ty, r20, r21, r22, tz, 0.0, 0.0, 0.0, 1.0)
    return np.fromiter(flat, np.float64, 16).reshape(4, 4)




_NUMBER_ROW = re.compile(r"\[\s*(-?[0-9][-+0-9.eE]*(?:,\s*-?[0-9][-+0-9.eE]*)*)\s*\]")


def _compact_number_rows(text: str) -> str:
    """Put each list of plain numbers (matrix rows) on one line so a 4x4 reads as four lines."""
    return _NUMBER_ROW.sub(lambda m: "[" + ", ".join(s.strip() for s in m.group(1).split(",")) + "]", text)


def read_frames_file(path: str | os.PathLike) -> list[tuple[str, str, np.ndarray]]:
    """The static edges ``(parent, child, T_parent_child)`` a frames file holds, validated (``FrameFileError``
    naming the file and the problem): a session checks its ``[registry] load`` files with it before a run."""
    return [(p, c, T) for p, c, T, *_ in _read_frames_file(Path(path))]


def _read_frames_file(path: Path) -> list:
    """Parse and validate a frames file into ``(parent, child, T, source, meta, created)`` tuples."""
    def bad(problem: str) -> FrameFileError:
        return FrameFileError(f"{path}: {problem}")

    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise bad("no such file; save one with FrameRegistry.save(path)") from None
    except OSError as exc:
        raise bad(f"cannot be read ({exc.strerror or exc})") from None
    if not raw.strip():
        raise bad("the file is empty; expected a JSON frames file written by FrameRegistry.save")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise bad("not UTF-8 text (a binary file?); expected a JSON frames file") from None
    try:
        doc = json_loads(text)
    except json.JSONDecodeError as exc:
        raise bad(f"not valid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    except ValueError as exc:
        raise bad(f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FILE_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise bad(f"not a surgapp frames file (expected \"format\": \"{FILE_FORMAT}\", got {got!r})")
    version = doc.get("version")
    if not isinstance(version, int) or version < 1:
        raise bad(f"\"version\" must be a positive integer, got {version!r}")
    if version > FILE_VERSION:
        raise bad(f"written by a newer surgapp (frames file version {version}, this one reads "
                  f"{FILE_VERSION}); upgrade surgapp")
    edges = doc.get("edges")
    if not isinstance(edges, list):
        raise bad(f"\"edges\" must be a list of edge objects, got {type(edges).__name__}")
    out, seen = [], set()
    for i, e in enumerate(edges):
        where = f"edges[{i}]"
        if not isinstance(e, dict):
            raise bad(f"{where} must be an object, got {type(e).__name__}")
        missing = [k for k in ("parent", "child", "T") if k not in e]
        if missing:
            raise bad(f"{where} lacks {', '.join(repr(k) for k in missing)}")
        p, c = e["parent"], e["child"]
        if not (isinstance(p, str) and p and isinstance(c, str) and c) or p == c:
            raise bad(f"{where}: parent and child must be two different non-empty names, got {p!r}, {c!r}")
        where = f"{where} ({p} -> {c})"
        if (p, c) in seen:
            raise bad(f"{where} appears twice")
        seen.add((p, c))
        try:
            T = _readonly(validate_T(e["T"], f"T_{p}_{c}"))
        except FrameError as exc:
            raise bad(f"{where}: {exc}") from None
        meta = e.get("meta", {})
        if not isinstance(meta, dict):
            raise bad(f"{where}: \"meta\" must be an object, got {type(meta).__name__}")
        source = e.get("source", "")
        if not isinstance(source, str):
            raise bad(f"{where}: \"source\" must be a string, got {type(source).__name__}")
        created = time.time()
        if "created_utc" in e:
            try:
                created = _dt.datetime.fromisoformat(str(e["created_utc"])).timestamp()
            except ValueError:
                raise bad(f"{where}: \"created_utc\" is not an ISO 8601 time: {e['created_utc']!r}") from None
        out.append((p, c, T, source, meta, created))
    return out
