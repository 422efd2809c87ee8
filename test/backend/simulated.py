"""Simulated drives fed to the back-end message by message, in any arrival order (the tests' front-end).

A drive is the simulator's (:func:`pgo_chordal.sim.simulator.simulate`): ``SimConfig()`` the garage
(275 s, 44 loop closures with seed 0), ``FIGURE_EIGHT_CONFIG`` the figure-eight of the
fault-injection scenarios (109 s, 60 loop closures with seed 11). A loop closure *arrives* at its
publication stamp (``t_j`` + the front-end's 0.2 s latency) plus an offset of the test's choosing;
odometry at its stamp. Truth: the drive's ground truth, interpolated at the keyframe stamps.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cache

import numpy as np

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.cli.replay import trajectory_at
from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.metrics import absolute_trajectory_error
from pgo_chordal.core.solver import Optimizer
from pgo_chordal.sim.simulator import FIGURE_EIGHT_CONFIG, SimConfig, SimulatedRun, simulate

DRIVES = {"garage": (SimConfig(), 0), "figure_eight": (FIGURE_EIGHT_CONFIG, 11)}


@cache
def drive(name: str) -> SimulatedRun:
    config, seed = DRIVES[name]
    return simulate(config, seed)


@dataclass
class Odometry:
    stamp_ns: int
    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None = None
    frame_id: str | None = None


@dataclass
class LoopClosure:
    stamp_i_ns: int
    stamp_j_ns: int
    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None = field(default=None, repr=False)


def odometry(run: SimulatedRun, R=None, t=None, frames=None) -> list[Odometry]:
    R = run.odom_R if R is None else R
    t = run.odom_t if t is None else t
    return [Odometry(int(s), R[k], t[k], None, None if frames is None else frames[k])
            for k, s in enumerate(run.stamps_ns.tolist())]


def loop_closures(run: SimulatedRun) -> list[LoopClosure]:
    lc = run.loop_closures
    return [LoopClosure(int(lc.stamp_i_ns[m]), int(lc.stamp_j_ns[m]), lc.R[m], lc.t[m], lc.covariance_standard[m])
            for m in range(len(lc))]


def arrivals(run: SimulatedRun, odometry_messages: list[Odometry], closures: list[LoopClosure],
             offsets_ns=None) -> list:
    """The messages in arrival order: odometry at its stamp, closure ``m`` at its publication stamp plus
    ``offsets_ns[m]`` (odometry first at equal times)."""
    published = run.loop_closures.publish_stamp_ns
    offsets = np.zeros(len(closures), dtype=np.int64) if offsets_ns is None else np.asarray(offsets_ns, np.int64)
    timed = [(m.stamp_ns, 0, k, m) for k, m in enumerate(odometry_messages)]
    timed += [(int(published[k]) + int(offsets[k]), 1, k, c) for k, c in enumerate(closures)]
    return [m for *_, m in sorted(timed, key=lambda x: x[:3])]


def feed(messages: list, config: BackendConfig | None = None, optimise: bool = True,
         backend: PoseGraphBackend | None = None, refine: bool = False, final: bool = True) -> PoseGraphBackend:
    """Every message to a back-end (the node's defaults), optimising whenever a run is due, as the node does; a
    final forced run (unless not ``final``). ``refine``: the refinement run too when it is due after a run (the
    node's worker when idle)."""
    backend = backend or PoseGraphBackend(config or BackendConfig())
    for m in messages:
        if isinstance(m, Odometry):
            assert backend.add_odometry(m.stamp_ns, m.R, m.t, m.covariance, frame_id=m.frame_id).accepted
        else:
            backend.add_loop_closure(m.stamp_i_ns, m.stamp_j_ns, m.R, m.t, m.covariance)
        if optimise and backend.optimize_pending() is not None and refine:
            backend.optimize_pending(refinement=True)
    if final:
        backend.optimize_pending(force=True)
    return backend


def ate(run: SimulatedRun, stamps: np.ndarray, R: np.ndarray, t: np.ndarray) -> float:
    inside, gt_R, gt_t = trajectory_at(stamps, run.stamps_ns, run.gt_R, run.gt_t)
    assert inside.all()
    return absolute_trajectory_error(R, t, gt_R, gt_t).position_rmse_m


def backend_ate(run: SimulatedRun, backend: PoseGraphBackend) -> float:
    snapshot = backend.snapshot()
    return ate(run, snapshot.stamps, snapshot.rotations, snapshot.translations)


def odometry_ate(run: SimulatedRun, backend: PoseGraphBackend) -> float:
    snapshot = backend.snapshot()
    return ate(run, snapshot.stamps, snapshot.odometry_rotations, snapshot.odometry_translations)


def restarted(run: SimulatedRun, k0: int, drop: int = 0):
    """The odometry of a front-end that restarts at sample ``k0``: from there it begins again at the identity
    (after ``drop`` samples lost before ``k0``); ``(R, t, kept sample indices)``."""
    R, t = run.odom_R.copy(), run.odom_t.copy()
    Ri, ti = se3.inverse(R[k0], t[k0])
    R[k0:], t[k0:] = se3.compose(Ri, ti, R[k0:], t[k0:])
    keep = np.setdiff1d(np.arange(run.num_samples), np.arange(k0 - drop, k0))
    return R, t, keep


def optimum_without_junction(run: SimulatedRun, backend: PoseGraphBackend, junction_ns: int) -> float:
    """ATE of the optimum of ``backend``'s graph (edges in use) without the odometry edge across ``junction_ns``:
    the estimate when the motion there is unknown (the reference of a restart)."""
    g = backend.graph_copy()
    stamps = backend.snapshot().stamps
    across = (g.edge_kinds == EDGE_KIND_ODOMETRY) & (stamps[g.edge_i] < junction_ns) & (stamps[g.edge_j] >= junction_ns)
    assert np.count_nonzero(across) == 1
    keep = (g.edge_weights > 0) & ~across
    graph = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.edge_i[keep], g.edge_j[keep],
                                  g.measurement_rotations[keep], g.measurement_translations[keep], g.information[keep],
                                  g.edge_kinds[keep])
    options = replace(backend.config.solver_options(), robust_kernel="none", max_iterations=100)
    result = Optimizer(options).optimize(graph)
    assert result.status == "converged", result.message
    return ate(run, stamps, result.rotations, result.translations)


@cache
def garage_messages() -> list:
    """The garage drive's messages in arrival order (odometry, loop closures at their publication stamps)."""
    run = drive("garage")
    return arrivals(run, odometry(run), loop_closures(run))


def before_a_late_closure(config: BackendConfig) -> tuple[PoseGraphBackend, LoopClosure]:
    """A back-end fed the garage drive up to two seconds after a loop closure that comes after a local run, but not
    that closure, its refinement due; and the closure."""
    messages = garage_messages()
    closures = [k for k, m in enumerate(messages) if isinstance(m, LoopClosure)]
    late = closures[len(closures) // 3]  # after a local run (the runs at the middle of this drive are whole)
    until = messages[late].stamp_j_ns + 2_000_000_000
    before = [m for k, m in enumerate(messages) if k != late and (k < late or getattr(m, "stamp_ns", 0) < until)]
    backend = feed(before, config, final=False)
    assert backend.refinement_due(), backend.optimization_history()[-1]
    return backend, messages[late]
