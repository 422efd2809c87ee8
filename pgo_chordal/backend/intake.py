"""Loop closures before they are placed: held while ahead of the odometry, and duplicates merged.

**Held** (docs/design.md §5.3). ROS 2 gives no order between two topics, and a front-end may be
faster than the odometry: a loop closure can arrive before the odometry of its stamps. One with a
stamp later than the newest odometry sample taken (or before any odometry) is *held*, at most
``loop_closure_hold_max_count`` of them, and placed as soon as the odometry reaches both its
stamps, as if it had arrived then: so it is matched exactly as one that arrives in order (in the
pending window, a keyframe is inserted at its stamp). When a closure would exceed the count, the one
furthest ahead (the latest stamp, of the held ones and the new one) is rejected
(``Reason.HOLD_OVERFLOW``). A closure is held for at most ``loop_closure_hold_max_s`` of odometry:
one whose stamps are further ahead of the newest odometry is rejected (``Reason.HOLD_EXPIRED``) --
when it arrives, or, held before any odometry, when the first odometry arrives. The bound is in
odometry stamps, not the clock: the result does not depend on the pace. (As the odometry only
advances, a closure held within the bound is placed once the odometry has advanced that far; while
no odometry comes, the held ones wait, bounded in number; ``PoseGraphBackend.flush_held_loop_closures``
places them against the odometry there is.) Closures reached by one odometry sample are placed in
stamp order. The held ones are kept in that order, so holding one, the duplicate test against them and
the odometry's look for those it reached cost a binary search each, not a pass over all of them: a burst
of a few thousand closures taken before their odometry (a bag replayed unpaced) is held whole.

**Duplicates.** A loop closure with the stamps and the measurement (rotation, translation and
covariance, to 1e-9 relative) of one taken before -- an edge, or held -- is merged into it: counted
(``loop_closures_duplicate``), not added again.

Both are part of a checkpoint (:meth:`LoopClosureIntake.state`): a resumed back-end holds the same
closures (their ``arrival`` tags are not kept: they belong to the process that received them) and
recognises the same duplicates.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.inputs import Outcome
from pgo_chordal.core.errors import Reason
from pgo_chordal.io.tum import stamp_text

__all__ = ["HeldLoopClosure", "LoopClosureIntake"]

_RTOL, _ATOL = 1e-9, 1e-12


@dataclass(eq=False)
class HeldLoopClosure:
    """A loop closure waiting for the odometry of its stamps."""

    stamp_i: int
    stamp_j: int
    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None
    arrival: object = None

    @property
    def latest_ns(self) -> int:
        return max(self.stamp_i, self.stamp_j)

    def same_as(self, R, t, covariance) -> bool:
        return _same(self.R, self.t, self.covariance, R, t, covariance)


def _latest(h: HeldLoopClosure) -> int:
    return h.latest_ns


def _stamp_order(h: HeldLoopClosure) -> tuple[int, int]:
    """The order the held closures are kept and placed in: latest stamp, then earliest."""
    return h.latest_ns, min(h.stamp_i, h.stamp_j)


def _same(R1, t1, cov1, R2, t2, cov2) -> bool:
    if (cov1 is None) != (cov2 is None):
        return False
    if not (np.allclose(R1, R2, rtol=_RTOL, atol=_ATOL) and np.allclose(t1, t2, rtol=_RTOL, atol=_ATOL)):
        return False
    if cov1 is None:
        return True
    scale = max(float(np.max(np.abs(cov1))), 1e-300)
    return bool(np.max(np.abs(np.asarray(cov1) - np.asarray(cov2))) <= _RTOL * scale)


class LoopClosureIntake:
    """The held loop closures and the measurements taken (module docstring). Not thread-safe."""

    def __init__(self, config: BackendConfig) -> None:
        self.config = config
        self.held: list[HeldLoopClosure] = []  # in _stamp_order, in arrival order among equals
        self._taken: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]] = {}

    # ---------------------------------------------------------------- duplicates
    def duplicate_of(self, stamp_i: int, stamp_j: int, R, t, covariance) -> str | None:
        """``"an edge"`` / ``"a held loop closure"`` when the closure was taken before, else ``None``."""
        for R0, t0, cov0 in self._taken.get((stamp_i, stamp_j), ()):
            if _same(R0, t0, cov0, R, t, covariance):
                return "an edge"
        latest = max(stamp_i, stamp_j)
        k = bisect.bisect_left(self.held, latest, key=_latest)
        while k < len(self.held) and self.held[k].latest_ns == latest:
            h = self.held[k]
            if h.stamp_i == stamp_i and h.stamp_j == stamp_j and h.same_as(R, t, covariance):
                return "a held loop closure"
            k += 1
        return None

    def remember(self, stamp_i: int, stamp_j: int, R, t, covariance) -> None:
        """A closure became an edge: later copies of it are duplicates."""
        self._taken.setdefault((stamp_i, stamp_j), []).append(
            (np.array(R, dtype=float), np.array(t, dtype=float),
             None if covariance is None else np.array(covariance, dtype=float)))

    # ---------------------------------------------------------------------- hold
    @property
    def enabled(self) -> bool:
        return self.config.loop_closure_hold_max_count > 0

    @staticmethod
    def ahead(stamp_i: int, stamp_j: int, newest_ns: int | None) -> bool:
        """A stamp later than the newest odometry sample taken (or no odometry yet)."""
        return newest_ns is None or max(stamp_i, stamp_j) > newest_ns

    def hold(self, closure: HeldLoopClosure, newest_ns: int | None) -> tuple[Outcome, list[HeldLoopClosure]]:
        """Hold ``closure`` (ahead of the odometry): its outcome, and a held one it pushed out (rejected)."""
        lead = None if newest_ns is None else closure.latest_ns - newest_ns
        if lead is not None and lead > self.config.loop_closure_hold_max_ns:
            return Outcome(False, Reason.HOLD_EXPIRED,
                           f"t {stamp_text(closure.latest_ns)} is {lead * 1e-9:.3f} s ahead of the newest odometry, "
                           f"more than loop_closure_hold_max_s ({self.config.loop_closure_hold_max_s} s)"), []
        evicted = []
        if len(self.held) >= self.config.loop_closure_hold_max_count:
            if closure.latest_ns >= self.held[-1].latest_ns:
                return Outcome(False, Reason.HOLD_OVERFLOW,
                               f"{len(self.held)} loop closures held already (loop_closure_hold_max_count) and this "
                               f"one is the furthest ahead"), []
            evicted.append(self.held.pop())
        bisect.insort_right(self.held, closure, key=_stamp_order)
        ahead = "no odometry yet" if lead is None else f"{lead * 1e-9:.3f} s ahead of the newest odometry"
        return Outcome(True, detail=f"held: t {stamp_text(closure.latest_ns)} is {ahead}", held=True), evicted

    def due(self, newest_ns: int) -> tuple[list[HeldLoopClosure], list[HeldLoopClosure]]:
        """Remove and return ``(placeable, expired)``: the held closures the odometry (newest sample
        ``newest_ns``) has reached, in stamp order, and those further ahead than ``loop_closure_hold_max_s``
        (held before any odometry)."""
        reached = bisect.bisect_right(self.held, newest_ns, key=_latest)
        beyond = bisect.bisect_right(self.held, newest_ns + self.config.loop_closure_hold_max_ns, lo=reached,
                                     key=_latest)
        placeable, expired = self.held[:reached], self.held[beyond:]
        if reached or beyond < len(self.held):
            self.held = self.held[reached:beyond]
        return placeable, expired

    def take_all(self) -> list[HeldLoopClosure]:
        """Remove and return every held closure, in stamp order."""
        held, self.held = self.held, []
        return held

    # --------------------------------------------------------------- checkpoints
    def state(self) -> dict[str, np.ndarray]:
        """Arrays of the held closures (``held_*``) and of the measurements taken (``taken_*``)."""
        def arrays(prefix, stamps, R, t, cov):
            out = {f"{prefix}_stamps": np.array(stamps, dtype=np.int64).reshape(-1, 2),
                   f"{prefix}_R": np.array(R, dtype=float).reshape(-1, 3, 3),
                   f"{prefix}_t": np.array(t, dtype=float).reshape(-1, 3),
                   f"{prefix}_covariance": np.array([np.full((6, 6), np.nan) if c is None else c for c in cov],
                                                    dtype=float).reshape(-1, 6, 6)}
            return out

        held = self.held
        taken = [(key, *m) for key, ms in self._taken.items() for m in ms]
        return {**arrays("held_loop_closure", [(h.stamp_i, h.stamp_j) for h in held], [h.R for h in held],
                         [h.t for h in held], [h.covariance for h in held]),
                **arrays("taken_loop_closure", [k for k, *_ in taken], [m[1] for m in taken], [m[2] for m in taken],
                         [m[3] for m in taken])}

    def restore(self, arrays) -> None:
        """The state of :meth:`state` (a checkpoint without them: nothing held, no duplicates known)."""
        self.held, self._taken = [], {}
        if "held_loop_closure_stamps" in arrays:
            stamps = np.asarray(arrays["held_loop_closure_stamps"], dtype=np.int64)
            for k in range(stamps.shape[0]):
                cov = np.asarray(arrays["held_loop_closure_covariance"][k], dtype=float)
                self.held.append(HeldLoopClosure(
                    int(stamps[k, 0]), int(stamps[k, 1]), np.asarray(arrays["held_loop_closure_R"][k], dtype=float),
                    np.asarray(arrays["held_loop_closure_t"][k], dtype=float), None if np.isnan(cov[0, 0]) else cov))
            self.held.sort(key=_stamp_order)  # stable: a checkpoint in this order stays as it is
        if "taken_loop_closure_stamps" in arrays:
            stamps = np.asarray(arrays["taken_loop_closure_stamps"], dtype=np.int64)
            for k in range(stamps.shape[0]):
                cov = np.asarray(arrays["taken_loop_closure_covariance"][k], dtype=float)
                self.remember(int(stamps[k, 0]), int(stamps[k, 1]), arrays["taken_loop_closure_R"][k],
                              arrays["taken_loop_closure_t"][k], None if np.isnan(cov[0, 0]) else cov)
