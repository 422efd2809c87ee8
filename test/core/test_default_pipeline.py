"""`pgo-chordal optimize IN -o OUT` with no flags reaches the best standard optimum anyone reaches.

References, run here: g2o (g2opy) Gauss-Newton and Levenberg-Marquardt from the file's estimate and
from our chordal initialisation, GTSAM Levenberg-Marquardt from its own InitializePose3 (scored with our
standard chi2, the cost g2o and we minimise), and our single-error modes. The default must end
``converged`` within 0.1% of the lowest of them (the issue's tolerance), on the small public datasets
and on the simulated garage graph (the one behind the sample bag). The bench reports the same on the
large datasets with the times.
"""

from __future__ import annotations

import json
import subprocess
import sys

import gtsam
import numpy as np
import pytest
from conftest import dataset_path
from g2o_reference import g2o_optimize, optimizer_for, poses_of

from pgo_chordal.bench.workers import gtsam_poses, gtsam_problem
from pgo_chordal.core import se3
from pgo_chordal.core.initialization import chordal_initialization
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.core.solver import Optimizer, SolverOptions
from pgo_chordal.io.g2o import read_g2o, write_g2o

TOLERANCE = 1e-3


def _garage(tmp_path):
    from pgo_chordal.sim.simulator import SimConfig, graph_from_run, simulate

    path = tmp_path / "garage.g2o"
    write_g2o(graph_from_run(simulate(SimConfig(), 7)).graph, path)
    return path


def _references(path) -> dict[str, float]:
    graph = read_g2o(path)
    R0, t0 = chordal_initialization(graph)
    found = {}
    for algorithm in ("gn", "lm"):
        for start, (R, t) in (("file", (None, None)), ("chordal", (R0, t0))):
            optimizer = optimizer_for(graph, R, t)
            g2o_optimize(graph, 100, algorithm, optimizer=optimizer)
            found[f"g2o {algorithm} from {start}"] = standard_chi2(graph, *poses_of(optimizer, graph.ids))
        for error in ("standard", "chordal-then-standard"):
            result = Optimizer(SolverOptions(error=error, algorithm=algorithm, max_iterations=100,
                                             finish_iterations=100)).optimize(graph, R0, t0)
            found[f"ours {error} {algorithm} from chordal"] = result.final_chi2
    factors, values = gtsam_problem(graph, graph.rotations, graph.translations)
    initial = gtsam.InitializePose3.initialize(factors)
    lm = gtsam.LevenbergMarquardtOptimizer(factors, initial, gtsam.LevenbergMarquardtParams()).optimize()
    found["gtsam lm from InitializePose3"] = standard_chi2(graph, *gtsam_poses(lm, graph.num_vertices))
    return {k: v for k, v in found.items() if np.isfinite(v)}


@pytest.mark.parametrize("name", ["tinyGrid3D", "smallGrid3D", "garage"])
def test_no_flags_reach_the_best_standard_optimum(name, tmp_path):
    path = _garage(tmp_path) if name == "garage" else dataset_path(name)
    out = tmp_path / "out.g2o"
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "optimize", str(path), "-o", str(out), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["status"] == "converged", summary["message"]
    assert "the default pipeline" in summary["pipeline"]
    references = _references(path)
    best = min(references.values())
    assert summary["final_chi2"] <= (1 + TOLERANCE) * best, (summary["final_chi2"], references)
    assert standard_chi2(read_g2o(out)) == pytest.approx(summary["final_chi2"], rel=1e-9)  # the file it wrote


def test_the_damped_fallback_takes_one_raising_step_and_damps_the_second():
    """From a far start (smallGrid3D, rotations 2 rad and positions 2 m off at random) plain GN raises the cost
    in consecutive steps; with ``damped_fallback`` a raising step is taken only after a lowering one, and every
    damped (LM) iteration lowers the cost."""
    graph = read_g2o(dataset_path("smallGrid3D"))
    rng = np.random.default_rng(3)
    R0 = graph.rotations @ se3.exp_so3(2.0 * rng.standard_normal((graph.num_vertices, 3)))
    t0 = graph.translations + 2.0 * rng.standard_normal(graph.translations.shape)
    plain = Optimizer(SolverOptions(error="standard", max_iterations=30)).optimize(graph, R0, t0)
    chi2 = [plain.initial_error_chi2] + [it.error_chi2 for it in plain.iterations]
    assert any(b > a and c > b for a, b, c in zip(chi2, chi2[1:], chi2[2:]))  # the premise
    damped = Optimizer(SolverOptions(error="standard", max_iterations=30, damped_fallback=True)).optimize(
        graph, R0, t0)
    assert damped.damped_iterations and damped.status != "fatal"
    chi2 = [damped.initial_error_chi2] + [it.error_chi2 for it in damped.iterations]
    assert not any(b > a and c > b for a, b, c in zip(chi2, chi2[1:], chi2[2:]))
    for k in damped.damped_iterations:
        assert damped.iterations[k].lm_lambda is not None and chi2[k + 1] < chi2[k]
