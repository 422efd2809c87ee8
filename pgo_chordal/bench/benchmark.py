"""``pgo-chordal bench``: our chordal / standard GN next to g2o (g2opy) and GTSAM, measured in one run.

What is measured, per dataset (every solver/dataset pair runs in a *fresh subprocess*, one
after the other, so peak memory is the child's own ``ru_maxrss`` and nothing is shared):

* **ms per iteration** (``periter``): ``--iterations`` GN iterations from the file's
  estimate, ``--repeats`` times; a repeat's figure is the median over its iterations and
  the table shows the median over repeats with their min/max. Ours: ``IterationRecord.seconds``
  (plus the split linearise+assemble / factorise / solve / rest, where "rest" is the
  retraction and the chi2 evaluations); g2o: its batch statistics (``time_iteration``);
  GTSAM: the wall time of each ``optimizer.iterate()``.
* **time to solution** (``tts``): wall time (set-up included, graph loading and
  conversion excluded) until the standard chi2 is within ``--tts-tolerance`` (0.1%) of the
  lowest value any solver reached on that dataset. Chi2 of g2o comes from its batch
  statistics; GTSAM's estimate is scored with our standard chi2 outside the timed region.
  ``chordal-then-standard`` starts from the chordal initialisation, whose time is reported
  separately and included in its figure; GTSAM LM is also run from that same estimate, computed
  and timed the same way in its own worker, so both figures include it. The ratio "after the
  initialisation" leaves it out of both.

GTSAM's factor graph is built from our :class:`PoseGraph`: ``BetweenFactorPose3`` with the
6x6 information re-ordered from g2o's ``(t, q_v)`` to GTSAM's tangent ``(omega, rho)`` with
``q_v ~ omega / 2``: ``Omega_gtsam = P^T Omega_g2o P``, ``P = [[0, I], [I/2, 0]]``, and a
tight prior on the gauge vertex. The conversion is checked on every dataset: GTSAM's error
at our standard optimum must equal ``0.5 * chi2`` to ~1e-3 (reported as ``gtsam/0.5chi2``).

Every worker calls :func:`pgo_chordal.core.solver.keep_freed_memory` (also for g2o and GTSAM,
whose C++ allocations go through the same glibc malloc), so all solvers get the same
allocator. BLAS: nothing is changed (``OPENBLAS_CORETYPE`` etc. as found); the kernel in
use is reported.
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import glob
import json
import math
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PUBLIC_DATASETS = ("smallGrid3D", "parking-garage", "sphere2500", "torus3D")
SYNTHETIC_SIZES = {"synthetic-10k": 10_000, "synthetic-50k": 50_000, "synthetic-200k": 200_000}
DEFAULT_DATASETS = (*PUBLIC_DATASETS, *SYNTHETIC_SIZES)
QUICK_DATASETS = ("smallGrid3D",)

# solver -> (library, what it runs)
PERITER_SOLVERS = ("ours-chordal-gn", "ours-standard-gn", "g2o-gn", "gtsam-gn")
TTS_RUNS = (  # (solver, initial estimate)
    ("ours-standard-gn", "file"),
    ("ours-standard-lm", "file"),
    ("ours-chordal-gn", "chordal"),
    ("ours-chordal-then-standard", "chordal"),
    ("g2o-gn", "file"),
    ("g2o-lm", "file"),
    ("gtsam-gn", "file"),
    ("gtsam-lm", "file"),
    ("gtsam-lm", "chordal"),
)
GAUGE_PRIOR_SIGMA = 1e-6


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--datasets", default=None,
                        help="comma-separated names: public datasets from $PGO_DATASETS and/or "
                             f"{', '.join(SYNTHETIC_SIZES)} (default: all)")
    parser.add_argument("--tts-datasets", default=None,
                        help="datasets that also get the time-to-solution runs (default: the public ones selected)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats of the per-iteration timing (default 3)")
    parser.add_argument("--iterations", type=int, default=10, help="GN iterations timed per repeat (default 10)")
    parser.add_argument("--large-iterations", type=int, default=3,
                        help="iterations per repeat on graphs of >= 50k vertices (default 3)")
    parser.add_argument("--large-repeats", type=int, default=1,
                        help="repeats on graphs of >= 50k vertices (default 1)")
    parser.add_argument("--large-timeout", type=float, default=400.0,
                        help="seconds allowed per worker on graphs of >= 50k vertices (default 400)")
    parser.add_argument("--tts-repeats", type=int, default=3,
                        help="repeats of each time-to-solution run, round-robin over the solvers (default 3)")
    parser.add_argument("--tts-iterations", type=int, default=30,
                        help="iteration cap of the time-to-solution runs (default 30)")
    parser.add_argument("--tts-tolerance", type=float, default=1e-3,
                        help="relative chi2 gap to the best value that counts as solved (default 1e-3)")
    parser.add_argument("--out", default="bench-results", help="directory for bench.md and bench.csv")
    parser.add_argument("--quick", action="store_true",
                        help="smoke test: smallGrid3D only, 1 repeat, 5 iterations")
    parser.add_argument("--no-gtsam", action="store_true", help="skip GTSAM")
    parser.add_argument("--no-g2o", action="store_true", help="skip g2o")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds allowed per worker (default 1800)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--rerender", metavar="BENCH_JSON",
                        help="write bench.md/.csv again from a bench.json (its measurements, this version's "
                             "time-to-solution ratios) into --out, without running anything")


def run(args: argparse.Namespace) -> int:
    if args.worker:
        result = _run_worker(json.loads(args.worker))
        print("BENCH-RESULT " + json.dumps(result))
        return 0
    if args.rerender:
        return _rerender(Path(args.rerender), Path(args.out))
    return _run_benchmark(args)


def _rerender(source: Path, out: Path) -> int:
    saved = json.loads(source.read_text())
    header, tables = saved["header"], saved["tables"]
    for dataset in dict.fromkeys(r["dataset"] for r in tables["tts"]):
        tts_ratios([r for r in tables["tts"] if r["dataset"] == dataset])
    tables["scaling"] = scaling_rows(tables["periter"])
    header["rerendered"] = f"{source} re-rendered on {time.strftime('%Y-%m-%d %H:%M:%S')}"
    out.mkdir(parents=True, exist_ok=True)
    _write_outputs(out, header, tables)
    return 0


def _write_outputs(out: Path, header: dict, tables: dict) -> None:
    markdown = render_markdown(header, tables)
    print(markdown)
    (out / "bench.md").write_text(markdown)
    (out / "bench.json").write_text(json.dumps({"header": header, "tables": tables}, indent=1, default=str))
    write_csv(out / "bench.csv", tables)
    print(f"# wrote {out / 'bench.md'}, {out / 'bench.csv'}, {out / 'bench.json'}")


# --------------------------------------------------------------------------- machine / BLAS
def blas_report() -> dict:
    """Which BLAS kernels numpy and cvxopt's CHOLMOD run on, MKL's threads (PARDISO), and the variables in force."""
    report = {name: os.environ.get(name) for name in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE",
                                                       "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    try:
        import threadpoolctl

        report["numpy"] = [{k: info.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
                           for info in threadpoolctl.threadpool_info()]
    except ImportError:
        report["numpy"] = _openblas_of("numpy", "libscipy_openblas*", "scipy_openblas_get_corename64_",
                                       "scipy_openblas_get_num_threads64_")
    report["cvxopt"] = _openblas_of("cvxopt", "libopenblas*", "openblas_get_corename", "openblas_get_num_threads")
    report["MKL_NUM_THREADS"] = os.environ.get("MKL_NUM_THREADS")
    report["KMP_BLOCKTIME"] = os.environ.get("KMP_BLOCKTIME")
    from pgo_chordal.core.linear_solver import mkl_runtime

    mkl = mkl_runtime()
    report["mkl"] = None if mkl is None else {"max_threads": int(mkl.MKL_Get_Max_Threads())}
    return report


def _openblas_of(package: str, pattern: str, corename: str, num_threads: str) -> dict | None:
    """threadpoolctl is not installed: ask the wheel's bundled OpenBLAS itself (ctypes)."""
    try:
        module = __import__(package)
        if package == "cvxopt":
            import cvxopt.cholmod  # noqa: F401  (loads the bundled OpenBLAS)
        libs = sorted(glob.glob(os.path.join(os.path.dirname(module.__file__), "..", f"{package}.libs", pattern)))
        lib = ctypes.CDLL(libs[0])
        getattr(lib, corename).restype = ctypes.c_char_p
        return {"library": os.path.basename(libs[0]), "kernel": getattr(lib, corename)().decode(),
                "num_threads": int(getattr(lib, num_threads)())}
    except (ImportError, IndexError, OSError, AttributeError) as exc:
        return {"error": str(exc)}


def machine_report() -> dict:
    def command(*argv: str) -> str:
        try:
            return subprocess.run(argv, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    lscpu = command("lscpu")
    keep = ("Model name", "CPU(s)", "Thread(s) per core", "L2 cache", "L3 cache", "Hypervisor vendor")
    lines = [" ".join(line.split()) for line in lscpu.splitlines() if line.split(":")[0].strip() in keep]
    versions = {}
    for name in ("numpy", "scipy", "mkl", "cvxopt", "pymetis", "g2opy", "gtsam"):
        try:
            from importlib.metadata import version

            versions[name] = version(name)
        except Exception:  # a missing package is just not reported
            versions[name] = None
    from pgo_chordal.core import accel as per_edge
    from pgo_chordal.core.linear_solver import mkl_runtime

    mkl = mkl_runtime()
    threads = (f"two threads from {per_edge.PARALLEL_FROM_EDGES} edges (MKL's OpenMP runtime)"
               if mkl is not None and per_edge.share_openmp_runtime(mkl) and mkl.MKL_Get_Max_Threads() >= 2
               else "one thread")
    return {"nproc": command("nproc"), "lscpu": lines, "python": platform.python_version(),
            "load_average": os.getloadavg(), "versions": versions, "kernels": f"{per_edge.ACTIVE}, {threads}"}


# --------------------------------------------------------------------------- synthetic graphs
def synthetic_graph(num_vertices: int, seed: int = 0):
    """A deterministic Manhattan-world pose graph: a drive on a street grid over two floors, odometry + loop closures.

    Streets run along the lattice lines ``x = 0 (mod 8)`` and ``y = 0 (mod 8)`` of a
    square sized for about four visits per street cell. The robot moves 1 m per step;
    at an intersection it goes straight (40%), turns left or right (25% each) or takes
    the ramp to the other floor (10%), and turns back at the border. A vertex that
    re-enters a cell visited at least 20 steps earlier gets a loop closure to the most
    recent such visit with probability 0.5 (a revisited street gives a run of closures,
    as a real front-end would). Measurements are the true relative poses with
    right-multiplied noise (0.02 m, 0.005 rad); the information is the inverse
    covariance in g2o's ``(t, q_v)`` (``q_v ~ rot/2``). The initial estimate composes
    the noisy odometry. Per-step Python code is fine here: this is a generator, not a
    solver path.
    """
    from pgo_chordal.core.graph import PoseGraph
    from pgo_chordal.core.se3 import compose, exp_so3, relative

    rng = np.random.default_rng(seed)
    floors, block = 2, 8
    side = block * max(2, int(round(math.sqrt(num_vertices * block / (8.0 * floors)) / block)))
    headings = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])
    position = np.zeros((num_vertices, 3), dtype=np.int64)
    heading = np.zeros(num_vertices, dtype=np.int64)
    choice = rng.random(num_vertices)
    for k in range(1, num_vertices):
        h, p = int(heading[k - 1]), position[k - 1].copy()
        if p[0] % block == 0 and p[1] % block == 0:  # an intersection
            if choice[k] < 0.10 and position[k - 1 - min(k - 1, 1), 2] == p[2]:
                p[2] = 1 - p[2]  # the ramp: a vertical step, same heading
                heading[k], position[k] = h, p
                continue
            if choice[k] < 0.35:
                h = (h + 1) % 4
            elif choice[k] < 0.60:
                h = (h - 1) % 4
        step = p + headings[h]
        if not (0 <= step[0] <= side and 0 <= step[1] <= side):
            h = (h + 2) % 4
            step = p + headings[h]
        heading[k], position[k] = h, step
    yaw = heading * (np.pi / 2)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((num_vertices, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    t = position * np.array([1.0, 1.0, 3.0])

    # loop closures: most recent earlier visit of the same cell, at least 20 steps back
    cell = (position[:, 2] * (side + 1) + position[:, 1]) * (side + 1) + position[:, 0]
    last_visit: dict[int, int] = {}
    loop_i, loop_j = [], []
    accept = rng.random(num_vertices) < 0.5
    for k in range(num_vertices):
        m = last_visit.get(int(cell[k]))
        if m is not None and k - m >= 20 and accept[k]:
            loop_i.append(m)
            loop_j.append(k)
        last_visit[int(cell[k])] = k
    ei = np.concatenate([np.arange(num_vertices - 1), np.asarray(loop_i, dtype=np.int64)])
    ej = np.concatenate([np.arange(1, num_vertices), np.asarray(loop_j, dtype=np.int64)])
    sigma_t, sigma_r = 0.02, 0.005
    ZR, Zt = relative(R[ei], t[ei], R[ej], t[ej])
    ZR, Zt = compose(ZR, Zt, exp_so3(rng.normal(scale=sigma_r, size=(ei.size, 3))),
                     rng.normal(scale=sigma_t, size=(ei.size, 3)))
    info = np.diag(np.r_[np.full(3, sigma_t ** -2), np.full(3, (sigma_r / 2) ** -2)])
    information = np.broadcast_to(info, (ei.size, 6, 6)).copy()
    # initial estimate: compose the noisy odometry (sequential: a prefix product)
    R0, t0 = np.empty_like(R), np.empty_like(t)
    R0[0], t0[0] = R[0], t[0]
    for k in range(1, num_vertices):
        t0[k] = R0[k - 1] @ Zt[k - 1] + t0[k - 1]
        R0[k] = R0[k - 1] @ ZR[k - 1]
    ids = np.arange(num_vertices)
    kinds = np.r_[np.zeros(num_vertices - 1, dtype=np.int64), np.ones(len(loop_i), dtype=np.int64)]
    return PoseGraph.from_arrays(ids, R0, t0, np.zeros(num_vertices, dtype=bool), ei, ej, ZR, Zt, information, kinds)


def _dataset_file(name: str, cache: Path) -> Path:
    if name in SYNTHETIC_SIZES:
        path = cache / f"{name}.g2o"
        if not path.exists():
            from pgo_chordal.io.g2o import write_g2o

            write_g2o(synthetic_graph(SYNTHETIC_SIZES[name]), path)
        return path
    directory = Path(os.environ.get("PGO_DATASETS", "/work/shared/datasets"))
    path = directory / f"{name}.g2o"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset (set PGO_DATASETS)")
    return path


# --------------------------------------------------------------------------- workers
def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _run_worker(spec: dict) -> dict:
    from pgo_chordal.core.solver import keep_freed_memory

    keep_freed_memory()
    solver = spec["solver"]
    library = solver.split("-")[0]
    runner = {"ours": _worker_ours, "g2o": _worker_g2o, "gtsam": _worker_gtsam}[library]
    result = runner(spec)
    result["peak_rss_mib"] = _peak_rss_mib()
    return result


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


# --------------------------------------------------------------------------- orchestration
@dataclass
class Measurement:
    dataset: str
    mode: str
    solver: str
    init: str
    result: dict | None
    error: str | None = None


def _spawn(spec: dict, timeout: float) -> tuple[dict | None, str | None]:
    argv = [sys.executable, "-m", "pgo_chordal.cli", "bench", "--worker", json.dumps(spec)]
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout:.0f} s"
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-RESULT "):
            return json.loads(line.removeprefix("BENCH-RESULT ")), None
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return None, f"exit {proc.returncode}: {tail}"


def _libraries_available(args) -> dict[str, bool]:
    available = {"ours": True}
    for library, flag in (("g2o", args.no_g2o), ("gtsam", args.no_gtsam)):
        if flag:
            available[library] = False
            continue
        try:
            __import__("g2opy" if library == "g2o" else "gtsam")
            available[library] = True
        except ImportError:
            available[library] = False
    return available


def _run_benchmark(args: argparse.Namespace) -> int:
    if args.quick:
        datasets = list(QUICK_DATASETS) if args.datasets is None else args.datasets.split(",")
        args.repeats, args.iterations = 1, 5
    else:
        datasets = list(DEFAULT_DATASETS) if args.datasets is None else args.datasets.split(",")
    if args.tts_datasets is None:
        tts_datasets = [d for d in datasets if d in PUBLIC_DATASETS]
    else:
        tts_datasets = [d for d in args.tts_datasets.split(",") if d]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    available = _libraries_available(args)
    given = sys.argv[sys.argv.index("bench") + 1:] if "bench" in sys.argv else []
    command = " ".join(["pgo-chordal", "bench", *(shlex.quote(a) for a in given)])
    header = {"command": command, "started": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine_report(),
              "blas": blas_report(), "libraries": available}
    print(f"# {command}", flush=True)
    measurements: list[Measurement] = []
    with tempfile.TemporaryDirectory(prefix="pgo-bench-") as tmp:
        cache = Path(tmp)
        for dataset in datasets:
            path = str(_dataset_file(dataset, cache))
            large = dataset in SYNTHETIC_SIZES and SYNTHETIC_SIZES[dataset] >= 50_000
            iterations = args.large_iterations if large else args.iterations
            repeats = args.large_repeats if large else args.repeats
            timeout = args.large_timeout if large else args.timeout
            # repeats round-robin over the solvers, each in a fresh process: a load spike on this
            # shared machine then hits every solver alike instead of one solver's whole series
            collected: dict[str, list] = {}
            for repeat in range(repeats):
                for solver in PERITER_SOLVERS:
                    if not available[solver.split("-")[0]] or collected.get(solver) is None and repeat:
                        continue
                    spec = {"solver": solver, "path": path, "mode": "periter", "repeats": 1,
                            "iterations": iterations, "fill": repeat == 0 and solver == "ours-chordal-gn"}
                    print(f"# {dataset}: {solver} per-iteration, repeat {repeat + 1}/{repeats} ...", flush=True)
                    result, error = _spawn(spec, timeout)
                    if result is None:
                        collected[solver] = None
                        measurements.append(Measurement(dataset, "periter", solver, "file", None, error))
                        continue
                    collected.setdefault(solver, []).append(result)
            for solver, results in collected.items():
                if results:
                    measurements.append(Measurement(dataset, "periter", solver, "file", _merge_repeats(results)))
            if dataset not in tts_datasets:
                continue
            optimum = _standard_optimum_file(path, cache, dataset)
            tts_repeats = 1 if args.quick else max(1, args.tts_repeats)
            for repeat in range(tts_repeats):
                for solver, init in TTS_RUNS:
                    if not available[solver.split("-")[0]]:
                        continue
                    spec = {"solver": solver, "path": path, "mode": "tts", "init": init,
                            "iterations": args.tts_iterations}
                    if solver == "gtsam-gn" and repeat == 0:
                        spec["check_poses"] = optimum
                    print(f"# {dataset}: {solver} from {init} time-to-solution, repeat {repeat + 1}/{tts_repeats} ...",
                          flush=True)
                    result, error = _spawn(spec, args.timeout)
                    measurements.append(Measurement(dataset, "tts", solver, init, result, error))
    _write_outputs(out, header, summarise(measurements, args.tts_tolerance))
    return 0


def _merge_repeats(results: list[dict]) -> dict:
    """One result from single-repeat workers: repeats and splits concatenated, memory as the worst repeat."""
    merged = dict(results[0])
    merged["repeats"] = [r for result in results for r in result["repeats"]]
    merged["peak_rss_mib"] = max(r["peak_rss_mib"] for r in results)
    merged["rss_before_mib"] = min(r["rss_before_mib"] for r in results)
    if "split" in merged:
        merged["split"] = {k: statistics.median(r["split"][k] for r in results) for k in merged["split"]}
    return merged


def _standard_optimum_file(path: str, cache: Path, dataset: str) -> str:
    """Our standard GN optimum (30 iterations from the file), saved for GTSAM's conversion check."""
    from pgo_chordal.core.solver import optimize
    from pgo_chordal.io.g2o import read_g2o

    result = optimize(read_g2o(path), error="standard", max_iterations=30)
    target = cache / f"{dataset}-standard-optimum.npz"
    np.savez(target, R=result.rotations, t=result.translations)
    return str(target)


# --------------------------------------------------------------------------- tables
def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else 1e3 * seconds


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not (b > 0):
        return None
    return a / b


def summarise(measurements: list[Measurement], tolerance: float) -> dict:
    """Per-iteration, split and time-to-solution rows (plain dicts, the CSV/Markdown source)."""
    periter, tts, checks = [], [], []
    datasets = list(dict.fromkeys(m.dataset for m in measurements))
    for dataset in datasets:
        rows = {}
        for m in (m for m in measurements if m.dataset == dataset and m.mode == "periter"):
            row = {"dataset": dataset, "solver": m.solver, "error": m.error}
            if m.result is not None:
                per_repeat = [statistics.median(r) for r in m.result["repeats"] if r]
                row.update({
                    "ms_per_iteration": _ms(statistics.median(per_repeat)),
                    "ms_min": _ms(min(per_repeat)), "ms_max": _ms(max(per_repeat)),
                    "repeats": len(per_repeat), "iterations": len(m.result["repeats"][0]),
                    "final_chi2": m.result.get("final_chi2"),
                    "peak_rss_mib": m.result["peak_rss_mib"],
                    "solver_rss_mib": m.result["peak_rss_mib"] - m.result["rss_before_mib"],
                })
                for key, value in m.result.get("split", {}).items():
                    row[f"{key}_ms"] = _ms(value)
                if "fill" in m.result:
                    row.update({"vertices": m.result["vertices"], "edges": m.result["edges"],
                                "fill_ratio": m.result["fill"].get("ratio"), "nnz_l": m.result["fill"].get("nnz_l"),
                                "factor_mflop": m.result["fill"].get("factor_mflop")})
            rows[m.solver] = row
        for row in rows.values():
            for ref in ("gtsam-gn", "g2o-gn"):
                base = rows.get(ref, {})
                row[f"x_{ref}"] = _ratio(row.get("ms_per_iteration"), base.get("ms_per_iteration"))
                row[f"mem_x_{ref}"] = _ratio(row.get("solver_rss_mib"), base.get("solver_rss_mib"))
            periter.append(row)
        runs = [m for m in measurements if m.dataset == dataset and m.mode == "tts" and m.result is not None]
        chi2s = [h[1] for m in runs for h in m.result["history"] if h[2] == "standard" and np.isfinite(h[1])]
        best = min(chi2s) if chi2s else None
        dataset_rows = {}
        for m in (m for m in measurements if m.dataset == dataset and m.mode == "tts"):
            row = dataset_rows.setdefault((m.solver, m.init), {
                "dataset": dataset, "solver": m.solver, "init": m.init, "error": None, "best_chi2": best,
                "repeats": 0, "_tts": [], "_tts_without_init": []})
            row["repeats"] += 1
            if m.result is None:
                row["error"] = m.error
                continue
            solved = [h for h in m.result["history"] if best is not None and h[1] <= best * (1 + tolerance)]
            init_s = m.result.get("init_seconds") or 0.0
            row["_tts"].append(solved[0][0] if solved else math.inf)
            row["_tts_without_init"].append(solved[0][0] - init_s if solved else math.inf)
            row.update({"iterations_to_solution": (m.result["history"].index(solved[0]) + 1) if solved else None,
                        "iterations_run": len(m.result["history"]),
                        "final_chi2": m.result.get("final_chi2"), "init_s": m.result.get("init_seconds"),
                        "wall_s": m.result["history"][-1][0] if m.result["history"] else None})
            if "conversion_check" in m.result:
                c = m.result["conversion_check"]
                checks.append({"dataset": dataset, "gtsam_error": c["gtsam_error"], "half_chi2": c["half_chi2"],
                               "relative_difference": c["gtsam_error"] / c["half_chi2"] - 1.0})
        for row in dataset_rows.values():
            # median over the repeats; a repeat that never got within the tolerance counts as infinitely slow
            times, without_init = row.pop("_tts"), row.pop("_tts_without_init")
            finite = [x for x in times if math.isfinite(x)]
            median = statistics.median(times) if times else math.inf
            row["tts_s"] = median if math.isfinite(median) else None
            row["tts_min_s"], row["tts_max_s"] = (min(finite), max(finite)) if finite else (None, None)
            median_without = statistics.median(without_init) if without_init else math.inf
            row["tts_without_init_s"] = median_without if math.isfinite(median_without) else None
        tts += tts_ratios(list(dataset_rows.values()))
    return {"periter": periter, "tts": tts, "conversion": checks, "scaling": scaling_rows(periter),
            "tolerance": tolerance}


def scaling_rows(periter: list[dict]) -> list[dict]:
    """Log-log slopes of ms/iteration over the synthetic graphs, per solver (needs two sizes)."""
    scaling = []
    synthetic = [r for r in periter if r["dataset"] in SYNTHETIC_SIZES and r.get("ms_per_iteration")]
    for solver in ("ours-chordal-gn", "ours-standard-gn", "g2o-gn", "gtsam-gn"):
        pts = sorted((SYNTHETIC_SIZES[r["dataset"]], r["ms_per_iteration"], r["dataset"]) for r in synthetic
                     if r["solver"] == solver)
        if len(pts) < 2:
            continue
        ours = {r["dataset"]: r for r in synthetic if r["solver"] == "ours-chordal-gn"}
        work = [ours.get(p[2], {}).get("edges", 0) * (ours.get(p[2], {}).get("fill_ratio") or 0) for p in pts]
        edges = [ours.get(p[2], {}).get("edges", 0) for p in pts]
        row = {"solver": solver, "from": pts[0][2], "to": pts[-1][2]}
        row["slope_vs_edges"] = _slope(edges, [p[1] for p in pts])
        row["slope_vs_edges_x_fill"] = _slope(work, [p[1] for p in pts])
        row["slope_vs_factor_flops"] = _slope([ours.get(p[2], {}).get("factor_mflop") or 0 for p in pts],
                                              [p[1] for p in pts])
        # what the slope vs edges x fill would be if everything at the large end but the factorisation
        # took no time: a lower bound that no speed-up of the per-edge work can get under
        largest = next((r for r in synthetic if r["solver"] == solver and r["dataset"] == pts[-1][2]), {})
        factorisation = largest.get("factorize_ms", largest.get("linear_solver_ms"))
        row["slope_bound_factorisation_only"] = (
            _slope([work[0], work[-1]], [pts[0][1], factorisation]) if factorisation else None)
        scaling.append(row)
    return scaling


def tts_ratios(rows: list[dict]) -> list[dict]:
    """Adds the time-to-solution ratios to one dataset's rows (keyed by solver and initial estimate)."""
    by_key = {(r["solver"], r["init"]): r for r in rows}
    for row in rows:
        lm_same_init = by_key.get(("gtsam-lm", row["init"]), {})
        row["x_gtsam-lm_same_init"] = _ratio(row.get("tts_s"), lm_same_init.get("tts_s"))
        if row["init"] != "file" and not row["solver"].startswith("gtsam"):
            # the same comparison from the moment the estimate exists: the initialisation left out of both
            row["x_gtsam-lm_same_init_without_init"] = _ratio(row.get("tts_without_init_s"),
                                                              lm_same_init.get("tts_without_init_s"))
        row["x_g2o-gn"] = _ratio(row.get("tts_s"), by_key.get(("g2o-gn", "file"), {}).get("tts_s"))
    return rows


def _slope(x: list[float], y: list[float]) -> float | None:
    if min(x, default=0) <= 0 or min(y, default=0) <= 0:
        return None
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def _fmt(value, spec: str = ".1f") -> str:
    if value is None:
        return "—"
    if isinstance(value, float) and not np.isfinite(value):
        return "—"
    return format(value, spec)


def render_markdown(header: dict, tables: dict) -> str:
    machine = header["machine"]
    lines = [
        "# pgo-chordal bench", "",
        f"Command: `{header['command']}` (started {header['started']})"
        + (f"; {header['rerendered']}" if header.get("rerendered") else "") + ".", "",
        f"Machine: nproc={machine['nproc']}; " + "; ".join(machine["lscpu"]) + f"; Python {machine['python']}; "
        f"load average at start {', '.join(f'{x:.2f}' for x in machine['load_average'])}.",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items())
        + f"; our per-edge kernels: {machine.get('kernels', 'numpy')} (pgo_chordal/core/accel).",
        f"BLAS: `{json.dumps(header['blas'])}`.", "",
        "The machine is shared and noisy: compare the ratios within this run, not absolute times.", "",
        "## ms per GN iteration (median over repeats [min–max]); ratios to GTSAM GN and g2o GN", "",
        "| dataset | solver | ms/it [min–max] | × GTSAM GN | × g2o GN | lin+asm | factorise | solve | rest "
        "| peak RSS MiB (solver) | × mem GTSAM | × mem g2o | final chi2 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in tables["periter"]:
        if r.get("ms_per_iteration") is None:
            lines.append(f"| {r['dataset']} | {r['solver']} | failed: {r.get('error')} |" + " |" * 10)
            continue
        lin = r.get("linearize_ms")
        lines.append(
            f"| {r['dataset']} | {r['solver']} | {_fmt(r['ms_per_iteration'])} [{_fmt(r['ms_min'])}–"
            f"{_fmt(r['ms_max'])}] | {_fmt(r.get('x_gtsam-gn'), '.2f')} | {_fmt(r.get('x_g2o-gn'), '.2f')} | "
            f"{_fmt(lin)} | {_fmt(r.get('factorize_ms', r.get('linear_solver_ms')))} | {_fmt(r.get('solve_ms'))} | "
            f"{_fmt(r.get('rest_ms'))} | {_fmt(r['peak_rss_mib'], '.0f')} ({_fmt(r['solver_rss_mib'], '.0f')}) | "
            f"{_fmt(r.get('mem_x_gtsam-gn'), '.2f')} | {_fmt(r.get('mem_x_g2o-gn'), '.2f')} | "
            f"{_fmt(r.get('final_chi2'), '.6e')} |")
    lines += ["", "Ours: lin+asm = residual Jacobians, J^T Omega J and the scatter into H; factorise = numeric "
              "factorisation of the default backend (MKL PARDISO; iteration 0 also does the symbolic one); "
              "rest = retraction and the chi2 evaluations. g2o: lin+asm = residuals + linearise + quadratic "
              "form (its batch statistics), factorise column = its whole linear solve. Memory: peak RSS of the "
              "worker process, in brackets its growth after loading the graph; the ratios use the growth.", ""]
    shares = [r for r in tables["periter"] if r["solver"].startswith("ours") and r.get("linearize_ms")]
    if shares:
        lines += ["Linearise+assemble share of our iteration: " + ", ".join(
            f"{r['dataset']} {r['solver'].removeprefix('ours-')} {100 * r['linearize_ms'] / r['ms_per_iteration']:.0f}%"
            for r in shares) + ".", ""]
    fills = [r for r in tables["periter"] if r["solver"] == "ours-chordal-gn" and r.get("fill_ratio")]
    if fills:
        lines += ["Graphs: " + ", ".join(
            f"{r['dataset']} {r['vertices']} vertices / {r['edges']} edges, fill nnz(L)/nnz(tril H) = "
            f"{r['fill_ratio']:.2f}" + (f", {r['factor_mflop']} Mflop a factorisation" if r.get("factor_mflop") else "")
            for r in fills) + ".", "",
            "The flops are PARDISO's own count for its ordering of H (the slope against them says how our "
            "iteration grows with the factorisation's work, which edges x fill does not measure).", ""]
    if tables["scaling"]:
        lines += ["## Scaling on the synthetic graphs (log-log slope of ms/iteration)", "",
                  "| solver | from | to | slope vs edges | slope vs edges × fill | slope vs factorisation flops | "
                  "bound: factorisation alone at the large end |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in tables["scaling"]:
            lines.append(f"| {r['solver']} | {r['from']} | {r['to']} | {_fmt(r['slope_vs_edges'], '.2f')} | "
                         f"{_fmt(r['slope_vs_edges_x_fill'], '.2f')} | {_fmt(r.get('slope_vs_factor_flops'), '.2f')} | "
                         f"{_fmt(r.get('slope_bound_factorisation_only'), '.2f')} |")
        lines += ["", "The bound is the slope vs edges × fill between the whole iteration at the small end and the "
                  "factorisation alone at the large end: the slope if everything else at the large end took no "
                  "time (g2o: its whole linear solve).", ""]
    if tables["tts"]:
        lines += [f"## Time to solution (standard chi2 within {100 * tables['tolerance']:g}% of the best any solver "
                  "reached)", "",
                  "| dataset | solver | initial estimate | TTS s median [min–max] | × GTSAM LM (same init) | "
                  "× GTSAM LM after the init | × g2o GN | iterations to solution / run | init s | final chi2 | "
                  "best chi2 |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in tables["tts"]:
            if r.get("error"):
                lines.append(f"| {r['dataset']} | {r['solver']} | {r['init']} | failed: {r['error']} |" + " |" * 7)
                continue
            spread = (f" [{_fmt(r.get('tts_min_s'), '.3f')}–{_fmt(r.get('tts_max_s'), '.3f')}]"
                      if r.get("repeats", 1) > 1 and r.get("tts_min_s") is not None else "")
            lines.append(
                f"| {r['dataset']} | {r['solver']} | {r['init']} | {_fmt(r.get('tts_s'), '.3f')}{spread} | "
                f"{_fmt(r.get('x_gtsam-lm_same_init'), '.2f')} | "
                f"{_fmt(r.get('x_gtsam-lm_same_init_without_init'), '.2f')} | {_fmt(r.get('x_g2o-gn'), '.2f')} | "
                f"{_fmt(r.get('iterations_to_solution'), 'd')} / {_fmt(r.get('iterations_run'), 'd')} | "
                f"{_fmt(r.get('init_s'), '.3f')} | {_fmt(r.get('final_chi2'), '.6e')} | "
                f"{_fmt(r['best_chi2'], '.6e')} |")
        lines += ["", "— in the TTS column: never within the tolerance in the iterations run (the median counts such a "
                  "repeat as infinitely slow). Runs from the chordal initialisation (ours and GTSAM LM) include "
                  "the initialisation's time ('init s', computed in each worker); the column 'after the init' "
                  "leaves it out of both. Repeats go round-robin over the solvers, each in a fresh process.", ""]
    if tables["conversion"]:
        lines += ["## GTSAM information conversion check (error at our standard optimum vs 0.5 chi2)", "",
                  "| dataset | GTSAM error | 0.5 chi2 (ours) | relative difference |", "| --- | --- | --- | --- |"]
        for r in tables["conversion"]:
            lines.append(f"| {r['dataset']} | {r['gtsam_error']:.6e} | {r['half_chi2']:.6e} | "
                         f"{r['relative_difference']:.2e} |")
        lines.append("")
    return "\n".join(lines)


def write_csv(path: Path, tables: dict) -> None:
    rows = [{"table": "per_iteration", **r} for r in tables["periter"]]
    rows += [{"table": "time_to_solution", **r} for r in tables["tts"]]
    rows += [{"table": "conversion_check", **r} for r in tables["conversion"]]
    rows += [{"table": "scaling", **r} for r in tables["scaling"]]
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
