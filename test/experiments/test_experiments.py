"""The experiment pipeline (pgo_chordal.experiments): datasets, noise realisations, runs, the sweep on a
process pool and on Dask, the report, and the Section V-D error-function variants.

Table I itself (sample covariance of 1e5 draws of ``perturb_measurements`` within 2% of every
configuration) is tested in test_noise.py; here the same check is made one level up, on the
measurements :func:`noisy_graph` builds from a ground truth.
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

from pgo_chordal.cli import main as cli_main
from pgo_chordal.core import se3, standard_error
from pgo_chordal.core.noise import TABLE_I, noise_covariance_6d
from pgo_chordal.core.solver import Optimizer, SolverOptions
from pgo_chordal.experiments import datasets
from pgo_chordal.experiments.grid import ExperimentConfig, plan, run_sweep, unique_runs
from pgo_chordal.experiments.report import FIGURES, PAPER_TABLE_II
from pgo_chordal.experiments.runs import RunSpec, execute_run, outcome, paper_epsilon
from pgo_chordal.experiments.variants import VARIANTS
from pgo_chordal.io.g2o import read_g2o

SAMPLES = 100_000


def random_ground_truth(rng, num_edges: int) -> datasets.GroundTruth:
    """``num_edges`` disjoint random edges (vertex ``2k`` -> ``2k + 1``)."""
    n = 2 * num_edges
    R = se3.quat_to_rotmat(rng.normal(size=(n, 4)))
    t = rng.normal(scale=5.0, size=(n, 3))
    return datasets.GroundTruth("random", "random edges", R, t, np.arange(0, n, 2), np.arange(1, n, 2))


# --------------------------------------------------------------------------- noise realisations
@pytest.mark.parametrize("name", ["3A", "3B"])
def test_noisy_graph_measurements_carry_exactly_the_table_i_covariance(name, rng):
    gt = random_ground_truth(rng, SAMPLES)
    config = TABLE_I[name]
    graph = datasets.noisy_graph(gt, config, seed=7)
    true_R, true_t = se3.relative(gt.rotations[gt.edge_i], gt.translations[gt.edge_i],
                                  gt.rotations[gt.edge_j], gt.translations[gt.edge_j])
    # noise in the measurement's own frame, recovered independently of how it was composed
    local_R, local_t = se3.relative(true_R, true_t, graph.measurement_rotations, graph.measurement_translations)
    noise = np.hstack([local_t, se3.log_so3(local_R)])
    expected = np.diag(np.concatenate([config.sigma_t, config.sigma_R]))
    cov = np.cov(noise.T)
    np.testing.assert_allclose(np.diag(cov), np.diag(expected), rtol=0.02)
    correlation = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(correlation - np.eye(6))) < 0.02
    # every edge's information is the inverse noise covariance (standard parametrisation)
    np.testing.assert_allclose(graph.information, np.broadcast_to(np.linalg.inv(noise_covariance_6d(config)),
                                                                  (SAMPLES, 6, 6)))


def test_same_seed_gives_identical_graphs_and_another_seed_does_not():
    gt = datasets.load("tiny-s-man")
    a = datasets.noisy_graph(gt, TABLE_I["3B"], seed=datasets.realisation_seed("tiny-s-man", "3B", 4))
    b = datasets.noisy_graph(gt, TABLE_I["3B"], seed=datasets.realisation_seed("tiny-s-man", "3B", 4))
    c = datasets.noisy_graph(gt, TABLE_I["3B"], seed=datasets.realisation_seed("tiny-s-man", "3B", 5))
    for name in ("measurement_rotations", "measurement_translations", "information", "rotations", "edge_i", "edge_j"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.measurement_translations, c.measurement_translations)
    # the generators are deterministic too
    for first, second in zip(datasets.sim_manhattan(num_poses=300, seed=9), datasets.sim_manhattan(num_poses=300,
                                                                                                   seed=9),
                             strict=True):
        np.testing.assert_array_equal(first, second)
    assert not np.array_equal(datasets.sim_manhattan(num_poses=300, seed=9)[1],
                              datasets.sim_manhattan(num_poses=300, seed=10)[1])


def test_realisation_seed_is_the_same_in_another_process_with_another_hash_seed():
    code = "from pgo_chordal.experiments.datasets import realisation_seed; print(realisation_seed('s-man', '3B', 3))"
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) == datasets.realisation_seed("s-man", "3B", 3)
    assert datasets.realisation_seed("s-man", "3B", 3) != datasets.realisation_seed("s-man", "3B", 4)
    assert datasets.realisation_seed("s-man", "3B", 3) != datasets.realisation_seed("s-man", "3A", 3)


# --------------------------------------------------------------------------- datasets
def _connected(gt: datasets.GroundTruth) -> bool:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = gt.num_vertices
    adjacency = sp.coo_matrix((np.ones(gt.num_edges), (gt.edge_i, gt.edge_j)), shape=(n, n))
    return connected_components(adjacency, directed=False)[0] == 1


@pytest.mark.parametrize("name,vertices,edges", [("sph-b", 2500, 2499 + 49 * 50 * 3 - 50), ("tor-b", 5000, 9999),
                                                 ("grid", 1000, 2700), ("s-man", 3500, None)])
def test_generated_datasets_have_the_documented_sizes_and_are_valid(name, vertices, edges):
    gt = datasets.load(name)
    assert gt.num_vertices == vertices
    if edges is not None:
        assert gt.num_edges == edges
    assert _connected(gt)
    np.testing.assert_allclose(np.swapaxes(gt.rotations, 1, 2) @ gt.rotations, np.broadcast_to(np.eye(3),
                               gt.rotations.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(gt.rotations), 1.0, atol=1e-12)
    assert np.all(gt.edge_i != gt.edge_j)
    pairs = np.unique(np.stack([np.minimum(gt.edge_i, gt.edge_j), np.maximum(gt.edge_i, gt.edge_j)]), axis=1)
    assert pairs.shape[1] == gt.num_edges  # no duplicate edges
    np.testing.assert_array_equal(gt.edge_j[: vertices - 1], gt.edge_i[: vertices - 1] + 1)  # odometry chain first


def test_grid_edges_join_lattice_neighbours_and_sim_manhattan_closures_join_the_same_place():
    grid = datasets.load("grid")
    lengths = np.linalg.norm(grid.translations[grid.edge_j] - grid.translations[grid.edge_i], axis=1)
    np.testing.assert_allclose(lengths, 1.0)
    man = datasets.load("s-man")
    closures = man.edge_j != man.edge_i + 1
    assert closures.sum() > 1000
    np.testing.assert_array_equal(man.translations[man.edge_i[closures]], man.translations[man.edge_j[closures]])
    assert np.all(man.edge_j[closures] - man.edge_i[closures] >= 10)


def test_sphere_matches_g2o_create_sphere_geometry():
    R, t, ei, ej = datasets.sphere()
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 100.0)  # every pose on the radius-100 sphere
    # pose k = 60 (lap 1, index 10): Rz(-pi + 2 pi 10/50) Ry(-pi/2 + 61 pi / 2500), t = R (100, 0, 0)
    yaw, pitch = -np.pi + 2 * np.pi * 10 / 50, -np.pi / 2 + 61 * np.pi / 2500
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    np.testing.assert_allclose(R[60], Rz @ Ry, atol=1e-15)
    np.testing.assert_allclose(t[60], Rz @ Ry @ np.array([100.0, 0, 0]), atol=1e-12)
    # loop closures from lap f-1 index nn to lap f indices nn-1, nn, nn+1
    assert {(int(a), int(b)) for a, b in zip(ei, ej, strict=True)} >= {(10, 59), (10, 60), (10, 61)}


def test_gtsam_sphere_ground_truth_is_consistent_with_every_edge():
    gt = datasets.load("sph-gt")
    assert (gt.num_vertices, gt.num_edges) == (2500, 4949)
    # the loop closures agree with the composed odometry chain to the file's printed precision
    assert gt.provenance["max_loop_residual"] < 1e-3
    np.testing.assert_allclose(gt.rotations[0], np.eye(3))
    np.testing.assert_allclose(gt.translations[0], 0.0)


def test_real_benchmark_ground_truth_is_the_standard_optimum(tmp_path):
    path = dataset_path("smallGrid3D")
    (R, t, ei, ej), info = datasets.real_benchmark(path, tmp_path)
    graph = read_g2o(path)
    np.testing.assert_array_equal(ei, graph.edge_i)
    chi2 = standard_error.chi2(R[ei], t[ei], R[ej], t[ej], graph.measurement_rotations,
                               graph.measurement_translations, graph.information)
    assert chi2 == pytest.approx(4.581538e02, rel=1e-6)  # g2o's GN optimum (shared/datasets/README.md)
    assert info["start"] in ("file", "chordal-initialisation")
    (R2, _, _, _), _ = datasets.real_benchmark(path, tmp_path)  # second time: from the cache
    np.testing.assert_array_equal(R2, R)
    assert len(list(tmp_path.glob("smallGrid3D-*.npz"))) == 1


# --------------------------------------------------------------------------- variants (Section V-D)
def _numeric_jacobians(function, Ri, ti, Rj, tj, ZR, Zt, step=1e-6):
    m = Ri.shape[0]
    out = []
    for end in ("i", "j"):
        J = np.zeros((m, function.DIM, 6))
        for k in range(6):
            d = np.zeros((m, 6))
            d[:, k] = step
            if end == "i":
                plus = function.residuals(*function.retract(Ri, ti, d), Rj, tj, ZR, Zt)
                minus = function.residuals(*function.retract(Ri, ti, -d), Rj, tj, ZR, Zt)
            else:
                plus = function.residuals(Ri, ti, *function.retract(Rj, tj, d), ZR, Zt)
                minus = function.residuals(Ri, ti, *function.retract(Rj, tj, -d), ZR, Zt)
            J[:, :, k] = (plus - minus) / (2 * step)
        out.append(J)
    return out


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_jacobians_match_finite_differences_through_their_own_retraction(name, rng):
    function = VARIANTS[name]
    m = 200
    Ri, Rj = se3.quat_to_rotmat(rng.normal(size=(m, 4))), se3.quat_to_rotmat(rng.normal(size=(m, 4)))
    ti, tj = rng.normal(scale=3.0, size=(m, 3)), rng.normal(scale=3.0, size=(m, 3))
    RA, tA = se3.relative(Ri, ti, Rj, tj)
    # measurement errors up to ~1 rad: away from the Euler singularity (pitch = +-90 degrees)
    E_R, E_t = se3.exp_so3(rng.normal(scale=0.4, size=(m, 3))), rng.normal(size=(m, 3))
    ZR, Zt = se3.compose(RA, tA, *se3.inverse(E_R, E_t))
    e, Ji, Jj = function.linearize(Ri, ti, Rj, tj, ZR, Zt)
    np.testing.assert_allclose(e, function.residuals(Ri, ti, Rj, tj, ZR, Zt), atol=1e-12)
    assert e.shape == (m, function.DIM)
    numeric_i, numeric_j = _numeric_jacobians(function, Ri, ti, Rj, tj, ZR, Zt)
    np.testing.assert_allclose(Ji, numeric_i, atol=1e-6 * max(1.0, np.abs(Ji).max()))
    np.testing.assert_allclose(Jj, numeric_j, atol=1e-6 * max(1.0, np.abs(Jj).max()))


@pytest.mark.parametrize("name", ["standard-euler-err", "standard-euler-err-inc"])
def test_euler_error_information_gives_the_standard_chi2_for_small_errors(name, rng):
    gt = random_ground_truth(rng, 500)
    graph = datasets.noisy_graph(gt, TABLE_I["1B"], seed=3)
    function = VARIANTS[name]
    args = (gt.rotations[gt.edge_i], gt.translations[gt.edge_i], gt.rotations[gt.edge_j], gt.translations[gt.edge_j],
            graph.measurement_rotations, graph.measurement_translations)
    e_euler, e_quat = function.residuals(*args), standard_error.residuals(*args)
    chi2_euler = np.einsum("mi,mij,mj->", e_euler, function.information(graph, 0.1), e_euler)
    chi2_quat = np.einsum("mi,mij,mj->", e_quat, graph.information, e_quat)
    assert chi2_euler == pytest.approx(chi2_quat, rel=2e-3)


def test_variants_with_other_increments_reach_the_same_minimum_through_the_optimizer_hook():
    """Same cost, other increment: the same fixed point (the hook runs the variant's own maths)."""
    gt = datasets.load("tiny-grid")
    graph = datasets.noisy_graph(gt, TABLE_I["2B"], seed=11)
    for native, other in (("standard", "standard-euler-inc"), ("chordal", "chordal-quat-inc")):
        options = SolverOptions(error=native, max_iterations=50, epsilon=1e-3, relative_chi2_tolerance=1e-14,
                                step_tolerance=1e-12)
        reference = Optimizer(options).optimize(graph)
        variant = Optimizer(SolverOptions(error="chordal", max_iterations=50, epsilon=1e-3,
                                          relative_chi2_tolerance=1e-14, step_tolerance=1e-12),
                            error_module=VARIANTS[other]).optimize(graph)
        assert variant.status == reference.status == "converged"
        assert variant.final_error_chi2 == pytest.approx(reference.final_error_chi2, rel=1e-8)
        assert variant.final_chi2 == pytest.approx(reference.final_chi2, rel=1e-8)  # standard chi2 reported
        np.testing.assert_allclose(variant.translations, reference.translations, atol=1e-6)


# --------------------------------------------------------------------------- runs and outcomes
def test_run_from_ground_truth_records_per_iteration_standard_chi2_and_is_reproducible():
    spec = RunSpec("tiny-sphere", "3B", 0, "ground-truth", "chordal", iterations=20)
    first, second = execute_run(spec), execute_run(spec)
    assert first["chi2"] == second["chi2"] and first["final_chi2"] == second["final_chi2"]
    assert len(first["chi2"]) == len(first["seconds"]) + 1
    assert first["epsilon"] == paper_epsilon("3B") == 1e-6
    # the recorded chi2 is the standard chi2 of the noisy graph at the initial guess (the ground truth)
    gt = datasets.load("tiny-sphere")
    graph = datasets.noisy_graph(gt, TABLE_I["3B"], spec.seed)
    expected = standard_error.chi2(gt.rotations[gt.edge_i], gt.translations[gt.edge_i], gt.rotations[gt.edge_j],
                                   gt.translations[gt.edge_j], graph.measurement_rotations,
                                   graph.measurement_translations, graph.information)
    assert first["initial_chi2"] == pytest.approx(expected, rel=1e-12)
    assert first["final_chi2"] < first["initial_chi2"]


def test_outcome_uses_the_ground_truth_run_with_a_one_percent_tolerance():
    baseline = {"fatal": False, "final_chi2": 100.0}
    assert outcome({"fatal": False, "final_chi2": 100.9}, baseline) == "converged"
    assert outcome({"fatal": False, "final_chi2": 80.0}, baseline) == "converged"
    assert outcome({"fatal": False, "final_chi2": 101.1}, baseline) == "local-minimum"
    assert outcome({"fatal": True, "final_chi2": None}, baseline) == "fatal"
    assert outcome({"fatal": False, "final_chi2": 1.0}, {"fatal": True, "final_chi2": None}) == "local-minimum"


def test_default_plan_is_the_papers_protocol():
    blocks = plan(ExperimentConfig())
    table = blocks["table"]
    assert len(table) == 7 * 10 * 4 * 2
    assert list(dict.fromkeys(s.dataset for s in table)) == list(datasets.TABLE_II_DATASETS) == list(PAPER_TABLE_II)
    assert {s.noise for s in table} == {"3B"} and {s.iterations for s in table} == {100}
    assert {s.dataset for s in blocks["fig2"]} == {"s-man"} and {s.noise for s in blocks["fig2"]} == {"3A"}
    assert {(s.noise, s.init) for s in blocks["fig4"]} == {("3A", "ground-truth"), ("3B", "ground-truth")}
    assert {s.error for s in blocks["variants"]} == set(VARIANTS)
    # shared runs are planned once: the V-D block's chordal/standard runs (s-man 3B, 3 trials x 4 starts x 2)
    # and Fig. 4's 3B standard baseline are Table II runs
    assert len(unique_runs(blocks)) == sum(len(v) for v in blocks.values()) - 3 * 4 * 2 - 1


# --------------------------------------------------------------------------- the sweep
def test_quick_grid_runs_end_to_end_writes_table_and_figures_and_resumes(tmp_path):
    out, report = tmp_path / "out", tmp_path / "report"
    argv = ["experiment", "--quick", "--datasets", "tiny-sphere", "--noise", "3A,3B", "--trials", "1",
            "--iterations", "8", "--fig2", "tiny-s-man:3A", "--fig4", "tiny-sphere", "--variants", "tiny-grid:3B:1",
            "--out", str(out), "--report-dir", str(report), "--no-progress"]
    assert cli_main(argv) == 0
    runs = sorted((out / "runs").glob("*.json"))
    # table 2 noises x 4 starts x 2 errors, fig2 8, fig4 2 x 4 epsilons (its standard baselines are table runs),
    # variants 4 starts x 6 error functions
    assert len(runs) == 2 * 8 + 8 + 2 * 4 + 4 * 6
    for name in FIGURES.values():
        image = __import__("matplotlib.image", fromlist=["imread"]).imread(report / "figures" / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.std() > 0  # a real picture, not blank
    with open(report / "experiment-table2.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert [(r["noise"], r["init"]) for r in rows] == [(n, i) for n in ("3A", "3B")
                                                       for i in ("odometry", "spanning-tree", "chordal")]
    assert all(int(r["chordal_trials"]) == 1 and r["initial_chi2"] for r in rows)
    markdown = (report / "experiment-table2.md").read_text()
    assert "tiny-sphere" in markdown and "Table II (paper" in markdown and "4.38E+10" in markdown
    summary = json.loads((report / "experiment-summary.json").read_text())
    assert summary["command"].startswith("pgo-chordal experiment --datasets tiny-sphere")
    # resuming: nothing is recomputed
    stamps = {p: p.stat().st_mtime_ns for p in runs}
    assert cli_main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in runs} == stamps
    # --report-only with a larger plan: no run is made, the report says how many are missing
    more = [a if a != "1" else "2" for a in argv] + ["--report-only"]
    assert cli_main(more) == 0
    assert sorted((out / "runs").glob("*.json")) == runs
    notes = json.loads((report / "experiment-summary.json").read_text())["notes"]
    assert notes["planned_runs_missing"] == 2 * 8 + 8  # realisation 1 of the table (2 noises) and of fig2


def _numbers(record: dict) -> dict:
    return {k: record[k] for k in ("key", "status", "chi2", "final_chi2", "ate_position_m", "ate_rotation_rad",
                                   "seed", "epsilon")}


def test_dask_path_gives_the_same_numbers_as_the_local_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    specs = [RunSpec("tiny-torus", "3B", r, init, error, iterations=10)
             for r in (0, 1) for init in ("ground-truth", "spanning-tree") for error in ("chordal", "standard")]
    specs.append(RunSpec("tiny-grid", "3A", 0, "odometry", "standard-euler-err", iterations=10))
    local = run_sweep(specs, tmp_path / "local", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run_sweep(specs, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    assert set(local) == set(remote) == {s.key for s in specs}
    for key in local:
        assert _numbers(remote[key]) == _numbers(local[key])
    assert {r["worker"] for r in remote.values()}.isdisjoint({os.getpid()})


# --------------------------------------------------------------------------- the committed reproduction
def test_the_committed_cache_renders_the_committed_tables(tmp_path):
    """docs/experiment-* are what ``--report-only`` makes of docs/experiment-cache.tar.xz with the recorded command.

    Text outputs compared exactly (their numbers come from the cache, not from this CPU); the figures' PNG
    bytes depend on matplotlib's version and are only checked to be written.
    """
    import shlex
    import tarfile

    docs = REPO / "docs"
    with tarfile.open(docs / "experiment-cache.tar.xz") as archive:
        archive.extractall(tmp_path / "out", filter="data")
    committed = json.loads((docs / "experiment-summary.json").read_text())
    argv = shlex.split(committed["command"])[1:]
    for flag, value in (("--out", tmp_path / "out"), ("--report-dir", tmp_path / "report")):
        argv[argv.index(flag) + 1] = str(value)
    assert cli_main([*argv, "--report-only", "--no-progress"]) == 0
    report = tmp_path / "report"
    for name in ("experiment-table2.csv", "experiment-table2.md", "experiment-claims.md"):
        assert (report / name).read_text() == (docs / name).read_text(), name
    rendered = json.loads((report / "experiment-summary.json").read_text())
    volatile = ("command", "wall_seconds_this_invocation")
    for summary in (rendered, committed):
        for key in volatile:
            summary.pop(key, None)
            summary.get("notes", {}).pop(key, None)
    assert rendered == committed
    assert all((report / "figures" / name).stat().st_size > 10_000 for name in FIGURES.values())
