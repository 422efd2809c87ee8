"""Odometry discontinuities: a spike is rejected, a jump, a restart or a frame change starts a new segment.

Every odometry sample is compared with the previous one taken (docs/design.md §5.9). It is a
*discontinuity* when

* ``jump``: its step is faster than ``odometry_max_speed_m_s`` (beyond ``odometry_jump_tolerance_m``,
  which absorbs stamp jitter) or turns faster than ``odometry_max_angular_speed_rad_s`` (beyond
  ``odometry_jump_tolerance_rad``);
* ``origin_reset``: it lies at the odometry origin (within ``odometry_reset_tolerance_m``) and the
  previous one did not: a front-end that restarts begins again at its origin, whatever the time gap;
* ``covariance_reset`` (``odometry_covariance_source = "message"``, whose covariances are
  cumulative): the trace of its covariance fell below ``odometry_covariance_reset_ratio`` times the
  previous one's: the front-end's uncertainty restarted;
* ``frame_change``: its frame (``add_odometry(..., frame_id=...)``, the node passes
  ``header.frame_id/child_frame_id``) is not the previous one's.

A frame change starts a new segment at once. Any other discontinuity is *held*, and the next sample
decides: when the next one continues the previous sample taken (no discontinuity from it, and
nearer to it than to the held one) the held sample was a **spike**: it is rejected
(``Reason.ODOMETRY_SPIKE``) and nothing else changes. When the next one continues the held
sample, the held one starts a **new segment** (:meth:`~pgo_chordal.backend.keyframes.KeyframeGraph.add_odometry`
with its cause). When it continues neither, the held one is rejected as a spike and the next one
is judged against the previous sample again (held in turn if it is a discontinuity from it). So
one sample is held at most, for one message; nothing is folded into the graph silently, and every
decision is reported (:class:`Decision`, then the facade's counters and notices).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.backend.config import BackendConfig

__all__ = ["CAUSES", "Decision", "DiscontinuityFilter", "OdometrySample"]

CAUSES = ("origin_reset", "covariance_reset", "jump", "frame_change")
"""The causes of a new segment, in the order they are named when several apply."""


@dataclass(frozen=True)
class OdometrySample:
    """One odometry input (checked already): the pose, its covariance and frame."""

    stamp_ns: int
    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None = None
    frame_id: str | None = None


@dataclass(frozen=True)
class Decision:
    """What to do after a sample: the samples to take in order (with the cause when one starts a segment), the
    samples rejected as spikes (with why), and whether the sample offered is held (with why)."""

    take: tuple[tuple[OdometrySample, str | None, str], ...] = ()
    """``(sample, cause or None, why)``."""
    spikes: tuple[tuple[OdometrySample, str], ...] = ()
    held: str | None = None


@dataclass
class _Suspect:
    sample: OdometrySample
    causes: tuple[str, ...]
    why: str


class DiscontinuityFilter:
    """The previous sample taken, the held one, the current frame (module docstring). Not thread-safe."""

    def __init__(self, config: BackendConfig) -> None:
        self.config = config
        self._covariances = config.odometry_covariance_source == "message"
        self.previous: OdometrySample | None = None
        self.suspect: _Suspect | None = None
        self.frame_id: str | None = None

    @property
    def last_stamp_ns(self) -> int | None:
        """The stamp the next sample must follow: the held one's, else the previous one's."""
        if self.suspect is not None:
            return self.suspect.sample.stamp_ns
        return None if self.previous is None else self.previous.stamp_ns

    def discontinuity(self, a: OdometrySample, b: OdometrySample) -> tuple[tuple[str, ...], str]:
        """The causes (in :data:`CAUSES` order) that make ``b`` discontinuous from ``a``, and a sentence."""
        cfg = self.config
        dt = (b.stamp_ns - a.stamp_ns) * 1e-9
        distance = float(np.linalg.norm(b.t - a.t))
        angle = _angle(a.R, b.R)
        found: dict[str, str] = {}
        if cfg.odometry_reset_tolerance_m > 0 and (
                float(np.linalg.norm(b.t)) <= cfg.odometry_reset_tolerance_m < float(np.linalg.norm(a.t))):
            found["origin_reset"] = f"back at the odometry origin from {np.linalg.norm(a.t):.3f} m away"
        if self._covariances and cfg.odometry_covariance_reset_ratio > 0 and a.covariance is not None \
                and b.covariance is not None:
            trace_a, trace_b = float(np.trace(a.covariance)), float(np.trace(b.covariance))
            if trace_a > 0 and trace_b < cfg.odometry_covariance_reset_ratio * trace_a:
                found["covariance_reset"] = f"covariance trace fell from {trace_a:.3g} to {trace_b:.3g}"
        if cfg.odometry_max_speed_m_s > 0 and (
                distance > cfg.odometry_max_speed_m_s * dt + cfg.odometry_jump_tolerance_m):
            found["jump"] = f"a step of {distance:.3f} m in {dt:.3f} s"
        elif cfg.odometry_max_angular_speed_rad_s > 0 and (
                angle > cfg.odometry_max_angular_speed_rad_s * dt + cfg.odometry_jump_tolerance_rad):
            found["jump"] = f"a turn of {angle:.3f} rad in {dt:.3f} s"
        causes = tuple(c for c in CAUSES if c in found)
        return causes, "; ".join(found[c] for c in causes)

    @staticmethod
    def _distance(a: OdometrySample, b: OdometrySample) -> float:
        """How far apart two poses are: metres plus radians (1 m per rad)."""
        return float(np.linalg.norm(b.t - a.t)) + _angle(a.R, b.R)

    def offer(self, sample: OdometrySample) -> Decision:
        """Decide on ``sample`` (and on the held one); updates the state as if the decision is carried out."""
        previous, suspect = self.previous, self.suspect
        if previous is None:
            return self._taken(sample, Decision(take=((sample, None, ""),)))
        if sample.frame_id is not None and self.frame_id is not None and sample.frame_id != self.frame_id:
            spikes = () if suspect is None else ((suspect.sample, "followed by a frame change"),)
            why = f"frame {self.frame_id!r} -> {sample.frame_id!r}"
            return self._taken(sample, Decision(take=((sample, "frame_change", why),), spikes=spikes))
        causes, why = self.discontinuity(previous, sample)
        if suspect is None:
            if not causes:
                return self._taken(sample, Decision(take=((sample, None, ""),)))
            self.suspect = _Suspect(sample, causes, why)
            return Decision(held=f"{', '.join(causes)}: {why}; the next message decides: spike or new segment")
        self.suspect = None
        if not causes and self._distance(previous, sample) <= self._distance(suspect.sample, sample):
            spike = (suspect.sample, f"{suspect.why}, and the next message continues the one before")
            return self._taken(sample, Decision(take=((sample, None, ""),), spikes=(spike,)))
        if not self.discontinuity(suspect.sample, sample)[0]:
            start = (suspect.sample, suspect.causes[0], suspect.why)
            return self._taken(sample, Decision(take=(start, (sample, None, ""))))
        spike = (suspect.sample, f"{suspect.why}, and the next message continues neither it nor the one before")
        if not causes:
            return self._taken(sample, Decision(take=((sample, None, ""),), spikes=(spike,)))
        self.suspect = _Suspect(sample, causes, why)
        return Decision(spikes=(spike,), held=f"{', '.join(causes)}: {why}; the next message decides")

    def _taken(self, sample: OdometrySample, decision: Decision) -> Decision:
        self.previous = sample
        if sample.frame_id is not None:
            self.frame_id = sample.frame_id
        return decision

    # ================================================================ checkpoints
    def state(self) -> dict:
        """JSON-ready: the previous sample taken, the held one and the frame."""
        return {"previous": _sample_json(self.previous), "frame_id": self.frame_id,
                "suspect": None if self.suspect is None else {
                    "sample": _sample_json(self.suspect.sample), "causes": list(self.suspect.causes),
                    "why": self.suspect.why}}

    def restore(self, state: dict | None, latest) -> None:
        """The state of :meth:`state`; without one (an older checkpoint) the previous sample is ``latest`` (an
        :class:`~pgo_chordal.backend.odometry_history.OdometryPose` or ``None``)."""
        if state is None:
            self.previous = None if latest is None else OdometrySample(latest.stamp_ns, latest.R, latest.t,
                                                                         latest.covariance)
            self.suspect, self.frame_id = None, None
            return
        self.previous = _sample_of(state.get("previous"))
        self.frame_id = state.get("frame_id")
        suspect = state.get("suspect")
        self.suspect = None if suspect is None else _Suspect(_sample_of(suspect["sample"]),
                                                             tuple(suspect["causes"]), suspect["why"])


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The rotation angle of ``Ra^T Rb`` [rad] from its trace (to about 1e-8 rad near 0: enough for thresholds)."""
    cos = 0.5 * (float(np.einsum("ij,ij->", Ra, Rb)) - 1.0)
    return float(np.arccos(min(1.0, max(-1.0, cos))))


def _sample_json(sample: OdometrySample | None) -> dict | None:
    if sample is None:
        return None
    return {"stamp_ns": int(sample.stamp_ns), "R": np.asarray(sample.R).tolist(), "t": np.asarray(sample.t).tolist(),
            "covariance": None if sample.covariance is None else np.asarray(sample.covariance).tolist(),
            "frame_id": sample.frame_id}


def _sample_of(value: dict | None) -> OdometrySample | None:
    if value is None:
        return None
    cov = value.get("covariance")
    return OdometrySample(int(value["stamp_ns"]), np.array(value["R"], dtype=float), np.array(value["t"], dtype=float),
                          None if cov is None else np.array(cov, dtype=float), value.get("frame_id"))
