"""One run of the paper's protocol: dataset x noise x realisation x initial guess x error function.

:func:`execute_run` re-draws the noisy graph (:func:`.datasets.noisy_graph`, seed
:func:`.datasets.realisation_seed`), builds the initial guess, runs Gauss-Newton (or LM) for at
most ``iterations`` iterations and returns a JSON-ready dict: the **standard chi2** before the
first and after every iteration (for chordal runs the paper's "chordal reprojected" chi2), the
seconds of every iteration, the solver's status, and the ATE of the result against the ground
truth.

Choices where the paper leaves room (all the same for every dataset):

* ``epsilon`` of the 12-D information projection: 0.1 for the isotropic configurations (A)
  and 1e-6 for the anisotropic ones (B), the values of Sections V-B / V-C
  (:func:`paper_epsilon`); Fig. 4 overrides it.
* Early stopping: a run stops before ``iterations`` when the optimised chi2 changes by less than
  ``relative_tolerance`` (default 1e-6) relative, or the step norm is below 1e-9. Where the
  paper runs 100 iterations flat, a stopped run simply keeps its last value.
* Initial guesses (:data:`INITIALISATIONS`): ``ground-truth`` (the paper's baseline and its
  "optimum"), ``odometry``, ``spanning-tree``, ``chordal`` (c-init), all from
  :mod:`pgo_chordal.core.initialization` on the noisy graph, vertex 0 held at its true pose.

**Outcome** (:func:`outcome`), decided against the run of the same dataset, noise,
realisation and error function started from the ground truth (its final chi2 is the
"optimum"): ``fatal`` when the solver failed numerically (non-finite numbers or a system
matrix that is not positive definite: the paper's fatal failures); ``converged`` when the
final standard chi2 is at most ``(1 + CONVERGED_RTOL)`` times the optimum's, with
``CONVERGED_RTOL = 0.01``; otherwise ``local-minimum`` (stopped elsewhere, or still moving after
the iteration budget).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.information import Epsilon, RelativeEpsilon
from pgo_chordal.core.initialization import (
    chordal_initialization,
    odometry_initialization,
    spanning_tree_initialization,
)
from pgo_chordal.core.metrics import absolute_trajectory_error
from pgo_chordal.core.noise import TABLE_I
from pgo_chordal.core.solver import Optimizer, SolverOptions, keep_freed_memory
from pgo_chordal.experiments import datasets
from pgo_chordal.experiments.variants import SOLVER_NATIVE, VARIANTS

__all__ = [
    "CONVERGED_RTOL",
    "INITIALISATIONS",
    "RESULTS_VERSION",
    "RunContext",
    "RunSpec",
    "execute_run",
    "initial_guess",
    "outcome",
    "paper_epsilon",
]

RESULTS_VERSION = 1
"""Bumped when the meaning of a cached result changes (part of every cache key)."""

CONVERGED_RTOL = 0.01
"""A run ``converged`` when its final standard chi2 is within +1% of its ground-truth run's."""

INITIALISATIONS = ("ground-truth", "odometry", "spanning-tree", "chordal")
OUTCOMES = ("converged", "local-minimum", "fatal")

_INITIALISERS = {
    "odometry": odometry_initialization,
    "spanning-tree": spanning_tree_initialization,
    "chordal": chordal_initialization,
}


def paper_epsilon(noise: str) -> float:
    """``epsilon`` of Sections V-B / V-C: 0.1 for isotropic (``*A``) noise, 1e-6 for anisotropic (``*B``)."""
    return 0.1 if noise.endswith("A") else 1e-6


@dataclass(frozen=True)
class RunSpec:
    """Everything a run's numbers depend on (its cache key is a hash of these and the dataset's parameters)."""

    dataset: str
    noise: str
    realisation: int
    init: str
    error: str
    iterations: int = 100
    algorithm: str = "gn"
    epsilon: float | None = None  # None: paper_epsilon(noise)
    relative_tolerance: float = 1e-6
    relative_epsilon: float | None = None  # set: the relative floor with this factor instead of any epsilon

    def validate(self) -> None:
        if self.dataset not in datasets.DATASETS:
            raise PgoError(f"unknown dataset {self.dataset!r}; known: {', '.join(datasets.DATASETS)}")
        if self.noise not in TABLE_I:
            raise PgoError(f"unknown noise {self.noise!r}; Table I has {', '.join(sorted(TABLE_I))}")
        if self.init not in INITIALISATIONS:
            raise PgoError(f"unknown initialisation {self.init!r}; known: {', '.join(INITIALISATIONS)}")
        if self.error not in VARIANTS:
            raise PgoError(f"unknown error function {self.error!r}; known: {', '.join(VARIANTS)}")
        if self.iterations < 0:
            raise PgoError("iterations must be >= 0")

    @property
    def effective_epsilon(self) -> Epsilon:
        if self.relative_epsilon is not None:
            return RelativeEpsilon(self.relative_epsilon)
        return paper_epsilon(self.noise) if self.epsilon is None else float(self.epsilon)

    @property
    def epsilon_json(self) -> float | dict:
        """:attr:`effective_epsilon` as JSON: the float, or ``{"relative": factor}``."""
        e = self.effective_epsilon
        return {"relative": e.factor} if isinstance(e, RelativeEpsilon) else e

    @property
    def seed(self) -> int:
        return datasets.realisation_seed(self.dataset, self.noise, self.realisation)

    @property
    def key(self) -> str:
        """Stable hash of the spec, the dataset's parameters, the seed and :data:`RESULTS_VERSION`."""
        spec = asdict(self)
        if spec["relative_epsilon"] is None:  # the keys of the runs before the field existed stay theirs
            del spec["relative_epsilon"]
        payload = {"spec": spec, "epsilon": self.epsilon_json, "seed": self.seed,
                   "dataset": datasets.dataset_fingerprint(self.dataset), "version": RESULTS_VERSION}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        return f"{self.dataset}_{self.noise}_r{self.realisation}_{self.init}_{self.error}"


@dataclass(frozen=True)
class RunContext:
    """Where a run finds its inputs; not part of the results (not in the cache key)."""

    data_dir: str | None = None  # real benchmarks (default $PGO_DATASETS)
    cache_dir: str | None = None  # computed ground truth of the real benchmarks


def initial_guess(graph, ground_truth: datasets.GroundTruth, init: str) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of the initial guess ``init`` for the noisy ``graph``."""
    if init == "ground-truth":
        return ground_truth.rotations.copy(), ground_truth.translations.copy()
    return _INITIALISERS[init](graph)


def _optimizer(spec: RunSpec) -> Optimizer:
    native = spec.error in SOLVER_NATIVE
    options = SolverOptions(error=spec.error if native else "chordal", algorithm=spec.algorithm,
                            max_iterations=spec.iterations, epsilon=spec.effective_epsilon,
                            relative_chi2_tolerance=spec.relative_tolerance, step_tolerance=1e-9)
    if native:
        return Optimizer(options)
    return Optimizer(options, error_module=VARIANTS[spec.error])


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def execute_run(spec: RunSpec, context: RunContext | None = None) -> dict:
    """Run ``spec`` and return its JSON-ready record (see the module docstring).

    Keys: ``key``, ``spec``, ``seed``, ``epsilon``, ``num_vertices``, ``num_edges``, ``status``
    (solver status), ``fatal``, ``message``, ``initial_chi2``, ``final_chi2``, ``chi2`` (list:
    initial, then after each iteration), ``seconds`` (per iteration), ``init_seconds``,
    ``ate_position_m``, ``ate_rotation_rad``, ``worker`` (pid). Non-finite numbers are ``None``.
    """
    spec.validate()
    keep_freed_memory()
    context = context or RunContext()
    gt = datasets.load(spec.dataset, context.data_dir, context.cache_dir)
    graph = datasets.noisy_graph(gt, TABLE_I[spec.noise], spec.seed)
    t0 = time.perf_counter()
    R0, t0_ = initial_guess(graph, gt, spec.init)
    init_seconds = time.perf_counter() - t0
    result = _optimizer(spec).optimize(graph, R0, t0_)
    fatal = result.status == "fatal" or not np.isfinite(result.final_chi2)
    chi2 = [result.initial_chi2] + [it.chi2 for it in result.iterations]
    try:
        with np.errstate(all="ignore"):
            ate = absolute_trajectory_error(result.rotations, result.translations, gt.rotations, gt.translations)
        ate_position, ate_rotation = ate.position_rmse_m, ate.rotation_rmse_rad
    except (np.linalg.LinAlgError, ValueError):  # an estimate with non-finite poses has no alignment
        ate_position = ate_rotation = float("nan")
    return {
        "key": spec.key,
        "spec": asdict(spec),
        "seed": spec.seed,
        "epsilon": spec.epsilon_json,
        "num_vertices": gt.num_vertices,
        "num_edges": gt.num_edges,
        "status": result.status,
        "fatal": bool(fatal),
        "message": result.message,
        "initial_chi2": _finite_or_none(result.initial_chi2),
        "final_chi2": _finite_or_none(result.final_chi2),
        "chi2": [_finite_or_none(c) for c in chi2],
        "seconds": [float(it.seconds) for it in result.iterations],
        "init_seconds": init_seconds,
        "ate_position_m": _finite_or_none(ate_position),
        "ate_rotation_rad": _finite_or_none(ate_rotation),
        "worker": os.getpid(),
    }


def outcome(run: dict, baseline: dict | None, rtol: float = CONVERGED_RTOL) -> str:
    """``fatal`` / ``converged`` / ``local-minimum`` of ``run`` against its ground-truth ``baseline``.

    Without a usable baseline (missing, or itself fatal) a non-fatal run is ``local-minimum``.
    """
    if run["fatal"]:
        return "fatal"
    if baseline is None or baseline["fatal"] or baseline["final_chi2"] is None:
        return "local-minimum"
    return "converged" if run["final_chi2"] <= (1.0 + rtol) * baseline["final_chi2"] else "local-minimum"
