"""Compact history of every odometry sample, for stamp look-ups long after the fact.

The back-end (:mod:`pgo_chordal.backend.keyframes`) needs the odometry pose at an arbitrary stamp
twice: to insert a keyframe at a loop-closure stamp inside the pending window, and to
compensate the offset between a loop-closure stamp and the keyframe it is matched to,
which can be minutes old. Both read this one store.

Storage. Growable numpy arrays, no Python object per sample: stamps ``int64``, rotation
matrices ``(3, 3)`` and translations ``(3,)`` ``float64``, the travelled path length
``float64`` -- **112 bytes per sample** -- plus, only when odometry covariances are kept
(``odometry_covariance_source = "message"``), the message's cumulative 6x6 covariance
(288 bytes more, NaN when a message had none). Append is amortised O(1): the arrays double
until they hold ``max_samples``; then the oldest quarter is dropped and the live part moved
to the front (one copy per ``max_samples / 4`` appends). Memory is therefore bounded by
``max_samples * 112`` bytes (e.g. the default 360 000 samples, 5 hours at 20 Hz: 40 MB).
No decimation: every sample is kept until it falls off the end, so a look-up is exact at
sample stamps and interpolated between two neighbours otherwise.

Look-up (:meth:`OdometryHistory.pose_at`) within a tolerance: the sample itself when the
stamp is a sample stamp (bit-identical); between two samples the interpolation
``R = R_a exp(tau log(R_a^T R_b))``, ``t`` linear, path length and covariance linear (exact
for motion linear in translation with constant angular velocity); just outside the span,
the end sample; ``None`` when no sample is within the tolerance of the stamp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError

__all__ = ["BYTES_PER_SAMPLE", "BYTES_PER_SAMPLE_WITH_COVARIANCE", "OdometryHistory", "OdometryPose",
           "interpolate_pose"]

BYTES_PER_SAMPLE = 8 + 9 * 8 + 3 * 8 + 8
BYTES_PER_SAMPLE_WITH_COVARIANCE = BYTES_PER_SAMPLE + 36 * 8
_INITIAL_CAPACITY = 1024


@dataclass(frozen=True)
class OdometryPose:
    """An odometry pose ``odom_T_base`` at ``stamp_ns`` (a sample, or interpolated between two)."""

    stamp_ns: int
    R: np.ndarray
    t: np.ndarray
    path_length_m: float
    covariance: np.ndarray | None
    """Cumulative covariance (standard parametrisation), when the history keeps covariances."""


def interpolate_pose(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray, tau: float):
    """Pose at fraction ``tau`` in [0, 1] from ``a`` to ``b`` on SO(3) x R^3.

    ``R = R_a exp(tau log(R_a^T R_b))`` (slerp), ``t = (1 - tau) t_a + tau t_b``.
    """
    R = Ra @ se3.exp_so3(tau * se3.log_so3(Ra.T @ Rb))
    return se3.project_to_so3(R), (1.0 - tau) * ta + tau * tb


class OdometryHistory:
    """Every odometry sample (module docstring); not thread-safe (the back-end's lock guards it)."""

    def __init__(self, max_samples: int, keep_covariances: bool = False) -> None:
        if int(max_samples) < 2:
            raise PgoError(f"odometry history needs max_samples >= 2, got {max_samples}")
        self.max_samples = int(max_samples)
        self.keep_covariances = bool(keep_covariances)
        self.dropped = 0
        """Samples dropped from the old end so far (the bound was reached)."""
        self._begin = 0
        self._end = 0
        self._allocate(min(_INITIAL_CAPACITY, self.max_samples))

    def _allocate(self, capacity: int) -> None:
        live = slice(self._begin, self._end)
        n = self._end - self._begin
        old = getattr(self, "_stamps", None)
        stamps = np.zeros(capacity, dtype=np.int64)
        R = np.zeros((capacity, 3, 3))
        t = np.zeros((capacity, 3))
        path = np.zeros(capacity)
        cov = np.zeros((capacity, 6, 6)) if self.keep_covariances else None
        if old is not None and n:
            stamps[:n], R[:n], t[:n], path[:n] = old[live], self._R[live], self._t[live], self._path[live]
            if cov is not None:
                cov[:n] = self._cov[live]
        self._stamps, self._R, self._t, self._path, self._cov = stamps, R, t, path, cov
        self._begin, self._end = 0, n

    # ------------------------------------------------------------------ writing
    def append(self, stamp_ns: int, R: np.ndarray, t: np.ndarray, path_length_m: float,
               covariance: np.ndarray | None = None) -> None:
        """Add the newest sample (stamps must increase: the back-end checks before)."""
        capacity = self._stamps.shape[0]
        if self._end == capacity:
            if self._end - self._begin >= self.max_samples:
                drop = max(1, self.max_samples // 4)
                self._begin += drop
                self.dropped += drop
            n = self._end - self._begin
            grow = capacity < self.max_samples and n > capacity // 2
            self._allocate(min(2 * capacity, self.max_samples) if grow else capacity)
        k = self._end
        self._stamps[k] = stamp_ns
        self._R[k] = R
        self._t[k] = t
        self._path[k] = path_length_m
        if self._cov is not None:
            self._cov[k] = np.nan if covariance is None else covariance
        self._end += 1

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return self._end - self._begin

    @property
    def stamps(self) -> np.ndarray:
        """Stamps of the samples held, increasing (a view: copy it to keep it)."""
        return self._stamps[self._begin:self._end]

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays (capacity, not just the live samples)."""
        arrays = (self._stamps, self._R, self._t, self._path) + (() if self._cov is None else (self._cov,))
        return sum(a.nbytes for a in arrays)

    def sample(self, k: int) -> OdometryPose:
        """Sample ``k`` of those held (0 = oldest, -1 = newest)."""
        n = len(self)
        if not -n <= k < n:
            raise IndexError(f"odometry sample {k} of {n}")
        i = self._begin + (k % n)
        return self._pose(i)

    def _pose(self, i: int) -> OdometryPose:
        cov = None
        if self._cov is not None and not np.isnan(self._cov[i, 0, 0]):
            cov = self._cov[i].copy()
        return OdometryPose(int(self._stamps[i]), self._R[i].copy(), self._t[i].copy(), float(self._path[i]), cov)

    def first_index_since(self, stamp_ns: int) -> int:
        """Index (0 = oldest held) of the first sample with a stamp ``>= stamp_ns``."""
        return int(np.searchsorted(self.stamps, stamp_ns, side="left"))

    def pose_at(self, stamp_ns: int, tolerance_ns: int, first: int = 0,
                stop: int | None = None) -> OdometryPose | None:
        """The odometry at ``stamp_ns`` from samples ``first .. stop - 1`` (module docstring: never interpolated
        across ``first`` or ``stop``, e.g. an odometry segment's ends); ``None`` if none is close."""
        stamps = self.stamps[first:stop]
        if stamps.shape[0] == 0:
            return None
        k = int(np.searchsorted(stamps, stamp_ns, side="left"))
        if k < stamps.shape[0] and stamps[k] == stamp_ns:
            return self._pose(self._begin + first + k)
        gaps = [abs(int(stamps[c]) - stamp_ns) for c in (k - 1, k) if 0 <= c < stamps.shape[0]]
        if min(gaps) > tolerance_ns:
            return None
        if k == 0 or k == stamps.shape[0]:
            return self._pose(self._begin + first + (0 if k == 0 else stamps.shape[0] - 1))
        a, b = self._begin + first + k - 1, self._begin + first + k
        tau = (stamp_ns - int(self._stamps[a])) / (int(self._stamps[b]) - int(self._stamps[a]))
        R, t = interpolate_pose(self._R[a], self._t[a], self._R[b], self._t[b], tau)
        path = (1.0 - tau) * self._path[a] + tau * self._path[b]
        cov = None
        if self._cov is not None and not (np.isnan(self._cov[a, 0, 0]) or np.isnan(self._cov[b, 0, 0])):
            cov = (1.0 - tau) * self._cov[a] + tau * self._cov[b]
        return OdometryPose(int(stamp_ns), R, t, float(path), cov)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, np.ndarray]:
        """Copies of the samples held (for a checkpoint); :meth:`from_state` restores them."""
        live = slice(self._begin, self._end)
        out = {"stamps": self._stamps[live].copy(), "R": self._R[live].copy(), "t": self._t[live].copy(),
               "path_length": self._path[live].copy(), "dropped": np.array(self.dropped, dtype=np.int64)}
        if self._cov is not None:
            out["covariance"] = self._cov[live].copy()
        return out

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray], max_samples: int, keep_covariances: bool) -> OdometryHistory:
        """A history holding the samples of :meth:`state` (the newest ``max_samples`` of them)."""
        stamps = np.asarray(state["stamps"], dtype=np.int64)
        n = stamps.shape[0]
        R = np.asarray(state["R"], dtype=float)
        t = np.asarray(state["t"], dtype=float)
        path = np.asarray(state["path_length"], dtype=float)
        if R.shape != (n, 3, 3) or t.shape != (n, 3) or path.shape != (n,):
            raise PgoError(f"odometry history: inconsistent shapes {stamps.shape}, {R.shape}, {t.shape}, "
                           f"{path.shape}")
        if n > 1 and not np.all(np.diff(stamps) > 0):
            raise PgoError("odometry history: stamps are not increasing")
        cov = state.get("covariance")
        if keep_covariances and cov is not None and np.shape(cov) != (n, 6, 6):
            raise PgoError(f"odometry history: covariances have shape {np.shape(cov)}, expected {(n, 6, 6)}")
        history = cls(max_samples, keep_covariances)
        keep = slice(max(0, n - history.max_samples), n)
        history.dropped = int(state.get("dropped", 0)) + keep.start
        history._allocate(max(min(_INITIAL_CAPACITY, history.max_samples), n - keep.start))
        m = n - keep.start
        history._stamps[:m], history._R[:m], history._t[:m], history._path[:m] = (
            stamps[keep], R[keep], t[keep], path[keep])
        if history._cov is not None:
            history._cov[:m] = np.nan if cov is None else np.asarray(cov, dtype=float)[keep]
        history._begin, history._end = 0, m
        return history
