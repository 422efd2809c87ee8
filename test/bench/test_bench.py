"""``pgo-chordal bench --quick`` end to end on smallGrid3D: tables are written and every solver really solved it.

Not a timing test: it checks the benchmark's plumbing (fresh worker processes for our
solvers, g2opy and GTSAM, CSV/Markdown output) and that each solver's final standard
chi2 is g2o's reference optimum, so a benchmark that times a broken or mis-converted
problem fails here.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, dataset_path

from pgo_chordal.bench.graphs import loop_graph, synthetic_graph
from pgo_chordal.bench.workers import gtsam_information

REFERENCE_CHI2 = 4.581538e02  # g2o, 30 GN iterations (the benchmarks' published reference)
STANDARD_OPTIMISERS = {"ours-standard-gn", "ours-standard-lm", "ours-chordal-then-standard", "g2o-gn", "g2o-lm",
                       "gtsam-gn", "gtsam-lm"}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ, PGO_DATASETS=str(dataset_path("smallGrid3D").parent))
    proc = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "bench", "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stdout


def test_tables_are_printed_and_written(quick_run):
    out, stdout = quick_run
    markdown = (out / "bench.md").read_text()
    assert "## ms per GN iteration" in markdown and "## Time to solution" in markdown
    assert "| smallGrid3D | ours-chordal-gn |" in stdout
    rows = list(csv.DictReader(open(out / "bench.csv")))
    periter = {r["solver"] for r in rows if r["table"] == "per_iteration"}
    assert periter == {"ours-chordal-gn", "ours-standard-gn", "g2o-gn", "gtsam-gn"}
    for r in rows:
        if r["table"] == "per_iteration":
            assert float(r["ms_per_iteration"]) > 0
            assert float(r["peak_rss_mib"]) > 0
    ours = [r for r in rows if r["table"] == "per_iteration" and r["solver"].startswith("ours")]
    for r in ours:  # the split adds up to no more than the iteration
        parts = sum(float(r[k]) for k in ("linearize_ms", "factorize_ms", "solve_ms"))
        assert 0 < parts <= float(r["ms_per_iteration"]) * 1.05


def test_every_solver_reaches_the_g2o_reference(quick_run):
    out, _ = quick_run
    tables = json.loads((out / "bench.json").read_text())["tables"]
    runs = {(r["solver"], r["init"]): r for r in tables["tts"]}
    assert {s for s, _ in runs} >= STANDARD_OPTIMISERS | {"ours-chordal-gn"}
    for (solver, init), r in runs.items():
        assert r.get("error") is None, (solver, r.get("error"))
        if solver in STANDARD_OPTIMISERS:
            assert r["final_chi2"] == pytest.approx(REFERENCE_CHI2, rel=1e-3), (solver, init)
            assert r["tts_s"] is not None and r["tts_s"] > 0
        else:
            # chordal GN alone stops at the chordal optimum, above the standard one (docs/design.md §3.4)
            assert r["final_chi2"] > REFERENCE_CHI2 * (1 + 1e-3)
    assert tables["tts"][0]["best_chi2"] == pytest.approx(REFERENCE_CHI2, rel=1e-3)


def test_gtsam_conversion_check_is_reported(quick_run):
    out, _ = quick_run
    (check,) = json.loads((out / "bench.json").read_text())["tables"]["conversion"]
    # smallGrid3D's optimum has rotation residuals up to ~50 degrees, where q_v ~ omega/2 is a few % off
    assert abs(check["relative_difference"]) < 5e-2


def test_gtsam_information_is_the_g2o_quadratic_form(rng):
    """e_g2o = P e_gtsam with P = [[0, I], [I/2, 0]]: both quadratic forms agree exactly."""
    A = rng.normal(size=(6, 6))
    omega = A @ A.T + np.eye(6)
    e_gtsam = rng.normal(size=6)  # (omega, rho)
    e_g2o = np.r_[e_gtsam[3:], 0.5 * e_gtsam[:3]]  # (t, q_v)
    assert e_gtsam @ gtsam_information(omega) @ e_gtsam == pytest.approx(e_g2o @ omega @ e_g2o, rel=1e-12)


def test_synthetic_graph_is_deterministic_and_connected():
    a, b = synthetic_graph(600, seed=3), synthetic_graph(600, seed=3)
    np.testing.assert_array_equal(a.translations, b.translations)
    np.testing.assert_array_equal(a.edge_j, b.edge_j)
    assert a.num_vertices == 600 and a.num_edges > 600  # odometry chain plus loop closures
    assert np.all(a.edge_i < a.edge_j)


def test_the_warm_up_loop_closes_and_its_optimum_is_the_circle():
    """The 8-pose loop: odometry round a circle and one closure back to the start; the optimum lies within a
    few noise sigmas of the true circle (1 m a pose: radius 8 / 2 pi), far closer than the composed odometry."""
    from pgo_chordal.core.initialization import chordal_initialization
    from pgo_chordal.core.solver import Optimizer, SolverOptions

    g = loop_graph(8)
    assert (g.num_vertices, g.num_edges) == (8, 8) and (g.edge_i[-1], g.edge_j[-1]) == (7, 0)
    result = Optimizer(SolverOptions()).optimize(g, *chordal_initialization(g))
    assert result.status == "converged"
    radius = np.linalg.norm(result.translations[:, :2] - [0.0, 8 / (2 * np.pi)], axis=1)
    np.testing.assert_allclose(radius, 8 / (2 * np.pi), atol=0.1)
    assert np.abs(result.translations[:, 2]).max() < 0.1
    assert result.final_chi2 < result.initial_chi2


def test_scaling_slopes_and_the_factorisation_bound():
    """Power laws put into the summary come out as its slopes; the bound uses the large end's factorisation."""
    from pgo_chordal.bench.tables import Measurement, summarise

    sizes = {"synthetic-10k": 1.0, "synthetic-50k": 5.0, "synthetic-200k": 20.0}
    measurements = []
    for dataset, scale in sizes.items():
        edges, fill = int(10_000 * scale), 4.0 * scale ** 0.25  # edges x fill grows as scale^1.25
        ms = 40.0 * (edges * fill / 40_000.0) ** 1.2
        factorize = 0.2 * ms if scale == 1.0 else 0.7 * ms
        result = {"repeats": [[ms / 1e3] * 3], "split": {"linearize": 0.1 * ms / 1e3, "factorize": factorize / 1e3,
                                                         "solve": 0.0, "rest": 0.0},
                  "final_chi2": 1.0, "peak_rss_mib": 1.0, "rss_before_mib": 0.0, "vertices": edges, "edges": edges,
                  "fill": {"ratio": fill, "nnz_l": 1, "factor_mflop": int(1e9 * scale ** 1.5)}}
        measurements.append(Measurement(dataset, "periter", "ours-chordal-gn", "file", result))
    (row,) = summarise(measurements, 1e-3)["scaling"]
    assert row["slope_vs_edges_x_fill"] == pytest.approx(1.2)
    assert row["slope_vs_edges"] == pytest.approx(1.2 * 1.25)
    assert row["slope_vs_factor_flops"] == pytest.approx(1.2 * 1.25 / 1.5)
    # 0.7 of the large end's iteration against all of the small end's: 1.2 + log(0.7) / log(work ratio)
    assert row["slope_bound_factorisation_only"] == pytest.approx(1.2 + np.log(0.7) / np.log(20.0 ** 1.25))
