"""One solver on one dataset, in its own process: ours, g2o (g2opy), GTSAM (what is measured:
:mod:`pgo_chordal.bench.benchmark`)."""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time

import numpy as np

from pgo_chordal.bench.config import GAUGE_PRIOR_SIGMA


# --------------------------------------------------------------------------- workers
def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# the warm-up's graphs: the benchmark's synthetic street drive of 300 poses (1 794 unknowns), large enough that MKL
# runs PARDISO's parallel path, whose first use in a process costs up to 10 ms once (a 4-pose graph never reaches
# it), and a loop of 8 poses, small enough for our dense path (linear_solver.DENSE_UP_TO), whose code runs only there
WARM_UP_POSES = 300


def run_worker(spec: dict) -> dict:
    from pgo_chordal.core.solver import keep_freed_memory

    keep_freed_memory()
    solver = spec["solver"]
    library = solver.split("-")[0]
    runner = {"ours": _worker_ours, "g2o": _worker_g2o, "gtsam": _worker_gtsam}[library]
    if spec["mode"] == "tts":
        _warm_up(runner, spec)
    result = runner(spec)
    result["peak_rss_mib"] = _peak_rss_mib()
    return result


def _warm_up(runner, spec: dict) -> None:
    """Run ``spec`` once on a 300-pose graph and once on an 8-pose loop, untimed: no time-to-solution holds a
    library's one-time start-up.

    The first call into a library pays for what a process does once (MKL loads its CPU-specific kernels on
    the first PARDISO call, about 10 ms, and its parallel path's first use costs up to 10 ms more; GTSAM's
    first InitializePose3 is a few ms slower than the next; code that has not run yet is paged in, a few
    tenths of a millisecond for our dense small-graph path), a cost of the process, like the import, not of
    the problem; every solver's worker does the same.
    """
    from pgo_chordal.bench.graphs import loop_graph, synthetic_graph
    from pgo_chordal.io.g2o import write_g2o

    with tempfile.TemporaryDirectory() as directory:
        for name, graph in (("street", synthetic_graph(WARM_UP_POSES)), ("loop", loop_graph(8))):
            path = os.path.join(directory, f"warm-up-{name}.g2o")
            write_g2o(graph, path)
            warm_up = {**spec, "path": path, "iterations": 2}
            warm_up.pop("check_poses", None)  # the dataset's poses, not the warm-up graph's
            runner(warm_up)


def _initial_estimate(graph, init: str):
    """``(R, t, seconds)``: the file's estimate or the chordal initialisation."""
    if init == "file":
        return graph.rotations.copy(), graph.translations.copy(), 0.0
    from pgo_chordal.core.initialization import chordal_initialization

    t0 = time.perf_counter()
    R, t = chordal_initialization(graph)
    return R, t, time.perf_counter() - t0


def _worker_ours(spec: dict) -> dict:
    from pgo_chordal.core.solver import Optimizer, SolverOptions, keep_freed_memory
    from pgo_chordal.io.g2o import read_g2o

    keep_freed_memory()
    graph = read_g2o(spec["path"])
    rss_before = _rss_mib()
    kind = spec["solver"].removeprefix("ours-")
    algorithm = kind.rsplit("-", 1)[1] if kind.endswith(("-gn", "-lm")) else "gn"
    error = kind.removesuffix("-gn").removesuffix("-lm")
    R0, t0, init_seconds = _initial_estimate(graph, spec.get("init", "file"))
    if spec["mode"] == "periter":
        repeats, splits, final_chi2 = [], [], None
        for _ in range(spec["repeats"]):
            options = SolverOptions(error=error, algorithm=algorithm, max_iterations=spec["iterations"],
                                    relative_chi2_tolerance=0.0, step_tolerance=0.0)
            result = Optimizer(options).optimize(graph, R0, t0)
            its = result.iterations
            repeats.append([it.seconds for it in its])
            splits.append({
                "linearize": statistics.median(it.linearize_seconds for it in its),
                "factorize": statistics.median(it.factorize_seconds for it in its),
                "solve": statistics.median(it.solve_seconds for it in its),
                "rest": statistics.median(it.seconds - it.linearize_seconds - it.factorize_seconds
                                          - it.solve_seconds for it in its),
            })
            final_chi2 = result.final_chi2
        split = {k: statistics.median(s[k] for s in splits) for k in splits[0]}
        fill = _fill_ratio(graph) if spec.get("fill", True) else {}
        return {"repeats": repeats, "split": split, "final_chi2": final_chi2, "rss_before_mib": rss_before,
                "status": result.status, "fill": fill, "backend": result.backend,
                "vertices": graph.num_vertices, "edges": graph.num_edges}
    options = SolverOptions(error=error, algorithm=algorithm, max_iterations=spec["iterations"])
    history = []
    start = time.perf_counter()

    def record(it) -> None:
        history.append((time.perf_counter() - start + init_seconds, it.chi2, it.error))

    result = Optimizer(options).optimize(graph, R0, t0, callback=record)
    return {"history": history, "initial_chi2": result.initial_chi2, "final_chi2": result.final_chi2,
            "init_seconds": init_seconds, "status": result.status, "rss_before_mib": rss_before}


def _fill_ratio(graph) -> dict:
    """``nnz(L) / nnz(tril(H))`` of the default backend's factor (after the timing: CHOLMOD converts its factor)."""
    try:
        from pgo_chordal.core.solver import Optimizer, SolverOptions

        optimizer = Optimizer(SolverOptions(error="standard", max_iterations=1))
        optimizer.optimize(graph)
        solver, pattern = optimizer._linear_solver, optimizer._pattern
        nnz_l = solver.factor_nonzeros()
        fill = {"backend": solver.name, "nnz_h_lower": int(pattern.nnz_lower), "nnz_l": int(nnz_l),
                "ratio": nnz_l / pattern.nnz_lower}
        if solver.name == "pardiso":  # the factorisation's work, from a second analysis asked to count it
            from pgo_chordal.core.linear_solver import PardisoSolver

            counting = PardisoSolver(pattern.dim, pattern.rows, pattern.indptr, count_flops=True)
            counting.factorize(solver._values)
            fill["factor_mflop"] = counting.factor_mflop()
        return fill
    except Exception as exc:  # the fill is informative only
        return {"error": str(exc)}


def _g2o_optimizer(path: str, algorithm: str):
    import g2opy

    optimizer = g2opy.SparseOptimizer()
    if not optimizer.load(path):
        raise RuntimeError(f"g2o could not load {path}")
    vertices = optimizer.vertices()
    if not any(v.fixed() for v in vertices.values()):
        vertices[min(vertices)].set_fixed(True)
    block_solver = g2opy.BlockSolverSE3(g2opy.LinearSolverEigenSE3())
    make = g2opy.OptimizationAlgorithmGaussNewton if algorithm == "gn" else g2opy.OptimizationAlgorithmLevenberg
    optimizer.set_algorithm(make(block_solver))
    return optimizer


def _worker_g2o(spec: dict) -> dict:
    algorithm = spec["solver"].rsplit("-", 1)[1]
    optimizer = _g2o_optimizer(spec["path"], algorithm)
    rss_before = _rss_mib()
    if spec["mode"] == "periter":
        repeats, splits, final_chi2 = [], [], None
        for r in range(spec["repeats"]):
            if r:
                optimizer = _g2o_optimizer(spec["path"], algorithm)
            optimizer.initialize_optimization()
            optimizer.set_compute_batch_statistics(True)
            done = optimizer.optimize(spec["iterations"])
            stats = optimizer.batch_statistics()[:done]
            repeats.append([s.time_iteration for s in stats])
            splits.append({
                "linearize": statistics.median(s.time_residuals + s.time_linearize + s.time_quadratic_form
                                               for s in stats),
                "linear_solver": statistics.median(s.time_linear_solver for s in stats),
            })
            final_chi2 = float(stats[-1].chi2)
            del optimizer
        split = {k: statistics.median(s[k] for s in splits) for k in splits[0]}
        return {"repeats": repeats, "split": split, "final_chi2": final_chi2, "rss_before_mib": rss_before}
    start = time.perf_counter()
    optimizer.initialize_optimization()
    optimizer.compute_active_errors()
    initial_chi2 = float(optimizer.active_chi2())
    setup = time.perf_counter() - start
    optimizer.set_compute_batch_statistics(True)
    done = optimizer.optimize(spec["iterations"])
    cumulative, history = setup, []
    for s in optimizer.batch_statistics()[:done]:
        cumulative += s.time_iteration
        history.append((cumulative, float(s.chi2), "standard"))
    return {"history": history, "initial_chi2": initial_chi2, "final_chi2": history[-1][1] if history else None,
            "init_seconds": 0.0, "rss_before_mib": rss_before}


def gtsam_information(information_g2o: np.ndarray) -> np.ndarray:
    """g2o's ``(t, q_v)`` information to GTSAM's ``(omega, rho)``: ``P^T Omega P``, ``P = [[0, I], [I/2, 0]]``."""
    P = np.zeros((6, 6))
    P[:3, 3:] = np.eye(3)
    P[3:, :3] = 0.5 * np.eye(3)
    return P.T @ information_g2o @ P


def gtsam_problem(graph, R, t):
    """``(NonlinearFactorGraph, Values)`` of a PoseGraph: one BetweenFactorPose3 per edge, a prior on the gauge."""
    import gtsam

    factors = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(graph.num_vertices):
        values.insert(k, gtsam.Pose3(gtsam.Rot3(R[k]), t[k]))
    information = gtsam_information(graph.information)
    for k in range(graph.num_edges):
        Z = gtsam.Pose3(gtsam.Rot3(graph.measurement_rotations[k]), graph.measurement_translations[k])
        factors.add(gtsam.BetweenFactorPose3(int(graph.edge_i[k]), int(graph.edge_j[k]), Z,
                                             gtsam.noiseModel.Gaussian.Information(information[k])))
    for g in graph.gauge_indices():
        factors.add(gtsam.PriorFactorPose3(int(g), values.atPose3(int(g)),
                                           gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_PRIOR_SIGMA)))
    return factors, values


def gtsam_poses(values, n: int) -> tuple[np.ndarray, np.ndarray]:
    import gtsam

    rows = gtsam.utilities.extractPose3(values)  # key order = vertex index order
    return rows[:, :9].reshape(n, 3, 3).copy(), rows[:, 9:12].copy()


def _gtsam_optimizer(factors, values, algorithm: str):
    import gtsam

    if algorithm == "gn":
        return gtsam.GaussNewtonOptimizer(factors, values, gtsam.GaussNewtonParams())
    return gtsam.LevenbergMarquardtOptimizer(factors, values, gtsam.LevenbergMarquardtParams())


def _worker_gtsam(spec: dict) -> dict:
    from pgo_chordal.core.metrics import standard_chi2
    from pgo_chordal.io.g2o import read_g2o

    algorithm = spec["solver"].rsplit("-", 1)[1]
    graph = read_g2o(spec["path"])
    if spec.get("init") == "InitializePose3":  # GTSAM's own chordal initialisation, timed as its part
        factors, values = gtsam_problem(graph, graph.rotations, graph.translations)
        import gtsam

        a = time.perf_counter()
        values = gtsam.InitializePose3.initialize(factors)
        init_seconds = time.perf_counter() - a
        R0, t0 = gtsam_poses(values, graph.num_vertices)
    else:
        R0, t0, init_seconds = _initial_estimate(graph, spec.get("init", "file"))
        factors, values = gtsam_problem(graph, R0, t0)
    rss_before = _rss_mib()
    result = {"rss_before_mib": rss_before}
    if spec.get("check_poses"):
        # the information conversion: GTSAM's error at our standard optimum vs 0.5 * our chi2
        R, t = np.load(spec["check_poses"])["R"], np.load(spec["check_poses"])["t"]
        _, at_optimum = gtsam_problem(graph, R, t)
        result["conversion_check"] = {"gtsam_error": float(factors.error(at_optimum)),
                                      "half_chi2": 0.5 * standard_chi2(graph, R, t)}
    if spec["mode"] == "periter":
        repeats = []
        for _ in range(spec["repeats"]):
            optimizer = _gtsam_optimizer(factors, values, algorithm)
            seconds = []
            for _ in range(spec["iterations"]):
                a = time.perf_counter()
                optimizer.iterate()
                seconds.append(time.perf_counter() - a)
            repeats.append(seconds)
        R, t = gtsam_poses(optimizer.values(), graph.num_vertices)
        result.update({"repeats": repeats, "final_chi2": standard_chi2(graph, R, t)})
        return result
    history = []
    start = time.perf_counter()
    optimizer = _gtsam_optimizer(factors, values, algorithm)
    elapsed = time.perf_counter() - start
    previous = optimizer.error()
    for _ in range(spec["iterations"]):
        a = time.perf_counter()
        optimizer.iterate()
        elapsed += time.perf_counter() - a
        R, t = gtsam_poses(optimizer.values(), graph.num_vertices)  # scoring is not timed
        history.append((elapsed + init_seconds, standard_chi2(graph, R, t), "standard"))
        error = optimizer.error()
        if abs(previous - error) <= 1e-10 * max(previous, 1e-300):
            break
        previous = error
    result.update({"history": history, "initial_chi2": standard_chi2(graph, R0, t0),
                   "final_chi2": history[-1][1] if history else None, "init_seconds": init_seconds})
    return result
