"""MKL's threads on a shared CPU: chordal GN per iteration, quiet and beside one CPU-bound process.

Per dataset and condition, the median iteration (chordal GN from the chordal initialisation, 3 runs of
10 iterations, the first run's first iteration left out) of: one thread; two threads (with ``KMP_BLOCKTIME``
at MKL's default and at 0); the default, threads chosen by the load at each PARDISO analysis
(:mod:`pgo_chordal.core.threads`, at most two); and GTSAM's Gauss-Newton (``iterate()``, median of 10, from
the file's estimate, as ``pgo-chordal bench`` times it). The fixed settings run with
``PGO_ADAPTIVE_THREADS=0``. Each in a fresh process; the load is a Python busy loop started half a second
before. ``--repeats K`` runs the settings of a row K times, interleaved (one process of each setting, then
the next round), and prints each cell's median over the K processes with their range.

With ``--paired K`` the settings but ``KMP_BLOCKTIME`` (read once, when MKL starts) run in one process per
dataset and condition instead, with GTSAM, in K rounds of a block of 4 iterations each (a fresh optimizer
per block, so each block's PARDISO analysis chooses its threads; its first iteration, the analysis's, left
out; a pause of 0.3 s after each, so that no block runs beside the last one's OpenMP worker still spinning
for ``KMP_BLOCKTIME``, 200 ms): a node is one long-lived process, and beside the load what the host does
(here one thread's iteration is 9 or 17 ms from one process to the next, on either core, and drifts by a
third within one) then falls on every setting alike.
docs/performance.md, "Threads on a shared CPU", tables the outcome.

    python scripts/thread_policy.py [--datasets DIR] [--repeats K | --paired K] [NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

ONE_RUN = """
import json, sys
import numpy as np
from pgo_chordal.core.initialization import chordal_initialization
from pgo_chordal.core.linear_solver import set_mkl_threads
from pgo_chordal.core.solver import Optimizer, SolverOptions, keep_freed_memory
from pgo_chordal.io.g2o import read_g2o
set_mkl_threads(int(sys.argv[2]))
keep_freed_memory()
graph = read_g2o(sys.argv[1])
R0, t0 = chordal_initialization(graph)
optimizer = Optimizer(SolverOptions(error="chordal", max_iterations=10, relative_chi2_tolerance=0, step_tolerance=0))
seconds = optimizer.optimize(graph, R0, t0).seconds_per_iteration[1:]
for _ in range(2):
    seconds += optimizer.optimize(graph, R0, t0).seconds_per_iteration
print(json.dumps(1e3 * float(np.median(seconds))))
"""

FIXED = {"PGO_ADAPTIVE_THREADS": "0"}
SETTINGS = {  # label -> (threads, extra environment); threads 0: GTSAM
    "1 thread": (1, FIXED),
    "2 threads": (2, FIXED),
    "2 threads, KMP_BLOCKTIME=0": (2, {**FIXED, "KMP_BLOCKTIME": "0"}),
    "by the load (default)": (2, {}),
    "GTSAM GN": (0, {}),
}
GTSAM_RUN = """
import json, statistics, sys
from pgo_chordal.bench.workers import run_worker
r = run_worker({"solver": "gtsam-gn", "path": sys.argv[1], "mode": "periter", "repeats": 1, "iterations": 10})
print(json.dumps(1e3 * statistics.median(r["repeats"][0])))
"""

PAIRED = {"1 thread": (1, "0"), "2 threads": (2, "0"), "by the load (default)": (2, "1")}  # threads, adaptive
BLOCK_ITERATIONS = 4  # short blocks: the host's slow and fast spells fall on every setting alike
PAIRED_RUN = f"BLOCK_ITERATIONS = {BLOCK_ITERATIONS}\n" + """
import json, os, statistics, sys, time
from pgo_chordal.bench.workers import run_worker
from pgo_chordal.core.initialization import chordal_initialization
from pgo_chordal.core.linear_solver import set_mkl_threads
from pgo_chordal.core.solver import Optimizer, SolverOptions, keep_freed_memory
from pgo_chordal.io.g2o import read_g2o
settings = json.loads(sys.argv[3])
keep_freed_memory()
graph = read_g2o(sys.argv[1])
R0, t0 = chordal_initialization(graph)
options = SolverOptions(error="chordal", max_iterations=BLOCK_ITERATIONS, relative_chi2_tolerance=0, step_tolerance=0)
seconds = {label: [] for label in [*settings, "GTSAM GN"]}
for _ in range(int(sys.argv[2])):
    for label, (threads, adaptive) in settings.items():
        os.environ["PGO_ADAPTIVE_THREADS"] = adaptive
        set_mkl_threads(threads)
        seconds[label] += Optimizer(options).optimize(graph, R0, t0).seconds_per_iteration[1:]
        time.sleep(0.3)  # longer than KMP_BLOCKTIME: the last block's OpenMP worker stops spinning first
    gtsam = run_worker({"solver": "gtsam-gn", "path": sys.argv[1], "mode": "periter", "repeats": 1,
                        "iterations": BLOCK_ITERATIONS})
    seconds["GTSAM GN"] += gtsam["repeats"][0]
print(json.dumps({label: 1e3 * statistics.median(s) for label, s in seconds.items()}))
"""


def run_beside(load: bool, script: str, args: list[str], extra: dict | None = None):
    """The JSON value ``script`` prints last, run in a fresh interpreter (``KMP_BLOCKTIME`` and
    ``PGO_ADAPTIVE_THREADS`` only as ``extra`` sets them), beside a busy loop started half a second before when
    ``load``."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load else None
    try:
        time.sleep(0.5 if load else 0.0)
        env = {k: v for k, v in os.environ.items() if k not in ("KMP_BLOCKTIME", "PGO_ADAPTIVE_THREADS")}
        done = subprocess.run([sys.executable, "-c", script, *args], env={**env, **(extra or {})},
                              capture_output=True, text=True, cwd=REPO, check=True)
        return json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()


def paired_ms(path: Path, blocks: int, load: bool) -> dict[str, float]:
    """The median iteration of each of :data:`PAIRED`'s settings and GTSAM's, alternated in one process."""
    return run_beside(load, PAIRED_RUN, [str(path), str(blocks), json.dumps(PAIRED)])


def iteration_ms(path: Path, threads: int, extra: dict, load: bool) -> float:
    script, args = (GTSAM_RUN, [str(path)]) if threads == 0 else (ONE_RUN, [str(path), str(threads)])
    return run_beside(load, script, args, extra)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=["sphere2500", "parking-garage", "torus3D"])
    parser.add_argument("--datasets", type=Path, default=Path(os.environ.get("PGO_DATASETS", REPO.parent / "shared"
                                                                                            / "datasets")))
    parser.add_argument("--repeats", type=int, default=1, help="processes per setting and row (default 1)")
    parser.add_argument("--paired", type=int, default=0, metavar="K",
                        help="the settings alternated in one process, K blocks each (module docstring)")
    args = parser.parse_args(argv)
    if args.paired > 0:
        labels = [*PAIRED, "GTSAM GN"]
        print("| dataset | condition | " + " | ".join(labels) + " | default / 1 thread | default / GTSAM GN |")
        print("| --- | --- | " + " | ".join("---" for _ in labels) + " | --- | --- |")
        for name in args.names:
            for load in (False, True):
                ms = paired_ms(args.datasets / f"{name}.g2o", args.paired, load)
                default = ms["by the load (default)"]
                print(f"| {name} | {'one CPU-bound process beside' if load else 'quiet'} | "
                      + " | ".join(f"{ms[k]:.1f} ms" for k in labels)
                      + f" | {default / ms['1 thread']:.2f} | {default / ms['GTSAM GN']:.2f}x |", flush=True)
        return 0
    print("| dataset | condition | " + " | ".join(SETTINGS) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in SETTINGS) + " |")
    for name in args.names:
        for load in (False, True):
            path = args.datasets / f"{name}.g2o"
            rounds = [[iteration_ms(path, n, extra, load) for n, extra in SETTINGS.values()]
                      for _ in range(max(1, args.repeats))]
            cells = [cell([r[k] for r in rounds]) for k in range(len(SETTINGS))]
            print(f"| {name} | {'one CPU-bound process beside' if load else 'quiet'} | " + " | ".join(cells) + " |",
                  flush=True)
    return 0


def cell(ms: list[float]) -> str:
    """The median of the processes' figures, with their range when there are several."""
    if len(ms) == 1:
        return f"{ms[0]:.1f} ms"
    return f"{statistics.median(ms):.1f} ms ({min(ms):.1f}-{max(ms):.1f})"


if __name__ == "__main__":
    sys.exit(main())
