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
  initialisation" leaves it out of both. Before the timed run every worker runs the same spec once,
  untimed, on a 300-pose synthetic graph and on an 8-pose loop (:func:`pgo_chordal.bench.workers._warm_up`),
  so no figure holds a library's one-time start-up in the process (MKL loading its CPU-specific kernels
  on the first PARDISO call, about 10 ms, and the first use of its parallel path, up to 10 ms, which a
  4-pose graph does not reach; GTSAM's first ``InitializePose3``; the first run of code that only a
  few poses take, our dense path's).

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
import json
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pgo_chordal.bench.config import (
    DEFAULT_DATASETS,
    GARAGE_SIM,
    PERITER_SOLVERS,
    QUICK_DATASETS,
    SYNTHETIC_SIZES,
    TTS_DATASETS,
    TTS_RUNS,
)
from pgo_chordal.bench.graphs import dataset_file
from pgo_chordal.bench.machine import blas_report, machine_report
from pgo_chordal.bench.tables import Measurement, render_markdown, scaling_rows, summarise, tts_ratios, write_csv
from pgo_chordal.bench.workers import run_worker


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--datasets", default=None,
                        help="comma-separated names: public datasets from $PGO_DATASETS and/or "
                             f"{GARAGE_SIM} (the simulated garage), {', '.join(SYNTHETIC_SIZES)} (default: all)")
    parser.add_argument("--tts-datasets", default=None,
                        help="datasets that also get the time-to-solution runs (default: the public ones and "
                             f"{GARAGE_SIM} among those selected)")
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
        result = run_worker(json.loads(args.worker))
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



# --------------------------------------------------------------------------- orchestration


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
        tts_datasets = [d for d in datasets if d in TTS_DATASETS]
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
            path = str(dataset_file(dataset, cache))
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
