"""Step 3 (paper 004 IV, eq. 3): the online update of g_PC from one tracker snapshot of Mc and Mp.

After the camera arm or the PSM's passive joints move, g_McC (step 1) and g_MpP (step 2) still hold; only
g_MpMc changed.  One snapshot gives it by eq. 1; beyond the paper the snapshot is averaged over
``n_frames`` tracker frames (a single Polaris frame's orientation noise, levered over the marker-to-RCM
distance, costs about a millimetre).  The averaged readings are published as the latest N -> Mc and
N -> Mp edges, so ``lookup("P", "C")`` is eq. 3 through the registry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from surgapp.errors import PluginError

from surgapp_dvrk_calib import frames as F


@dataclass(frozen=True)
class Snapshot:
    T_N_Mc: np.ndarray
    T_N_Mp: np.ndarray
    frames: int  # readings with both markers
    dropped: int
    stamp: float


def snapshot(tracker: Any, n_frames: int, *, max_attempts: int | None = None) -> Snapshot:
    """Read the tracker until ``n_frames`` readings see both Mc and Mp; average each marker's poses."""
    mc, mp, dropped, stamp = [], [], 0, 0.0
    for _ in range(max_attempts or 3 * n_frames + 5):
        s = tracker.read()
        a, b = s.tools.get(F.MC), s.tools.get(F.MP)
        if a is None or b is None or not a.visible or not b.visible:
            dropped += 1
            continue
        mc.append(a.T_tracker_tool)
        mp.append(b.T_tracker_tool)
        stamp = s.stamp
        if len(mc) >= n_frames:
            break
    if not mc:
        raise PluginError(f"step 3: the tracker saw the camera marker Mc and the base marker Mp together in none of "
                          f"{dropped} readings; turn the tracker so both are in view")
    return Snapshot(mean_pose(np.array(mc)), mean_pose(np.array(mp)), len(mc), dropped, stamp)


def mean_pose(Ts: np.ndarray) -> np.ndarray:
    """Mean of nearby poses (N, 4, 4): mean position, chordal mean rotation (the sum of the rotation matrices
    projected onto SO(3) by one SVD).  Written here because ``geometry.mean_T`` validates every matrix in
    Python (~1 ms per 100 here) and step 3 must stay under a millisecond."""
    U, _, Vt = np.linalg.svd(Ts[:, :3, :3].sum(axis=0))
    out = np.eye(4)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out[:3, 3] = Ts[:, :3, 3].mean(axis=0)
    return out


def update(frames: Any, tracker: Any, n_frames: int) -> tuple[np.ndarray, Snapshot]:
    """Publish the averaged snapshot as the latest N -> Mc, N -> Mp edges and return g_PC (eq. 3)."""
    snap = snapshot(tracker, n_frames)
    stamp = max(float(frames.now()), snap.stamp)
    frames.set_many([(F.N, F.MC, snap.T_N_Mc), (F.N, F.MP, snap.T_N_Mp)], stamp=stamp,
                    source=f"{F.SOURCE} step 3 (mean of {snap.frames} frames)")
    return F.hand_eye(frames), snap


def g_PC(T_Mp_P: np.ndarray, snap: Snapshot, T_Mc_C: np.ndarray) -> np.ndarray:
    """Eq. 3 from the numbers alone (for the benchmark and the peer): inv(g_MpP) g_MpMc g_McC."""
    return F.eq3(T_Mp_P, F.eq1(snap.T_N_Mp, snap.T_N_Mc), T_Mc_C)
