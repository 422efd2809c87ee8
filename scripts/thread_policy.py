"""MKL's threads on a shared CPU: chordal GN per iteration, quiet and beside one CPU-bound process.

Per dataset and condition, the median iteration (chordal GN from the chordal initialisation, 3 runs of
10 iterations, the first run's first iteration left out) of: one thread; two threads (with ``KMP_BLOCKTIME``
at MKL's default and at 0); the default, threads chosen by the load at each PARDISO analysis
(:mod:`pgo_chordal.core.threads`, at most two); and GTSAM's Gauss-Newton (``iterate()``, median of 10, from
the file's estimate, as ``pgo-chordal bench`` times it). The fixed settings run with
``PGO_ADAPTIVE_THREADS=0``. Each in a fresh process; the load is a Python busy loop started half a second
before. docs/performance.md, "Threads on a shared CPU", tables the outcome.

    python scripts/thread_policy.py [--datasets DIR] [NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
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


def iteration_ms(path: Path, threads: int, extra: dict, load: bool) -> float:
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load else None
    try:
        time.sleep(0.5 if load else 0.0)
        env = {k: v for k, v in os.environ.items() if k not in ("KMP_BLOCKTIME", "PGO_ADAPTIVE_THREADS")}
        script, args = (GTSAM_RUN, [str(path)]) if threads == 0 else (ONE_RUN, [str(path), str(threads)])
        done = subprocess.run([sys.executable, "-c", script, *args], env={**env, **extra},
                              capture_output=True, text=True, cwd=REPO, check=True)
        return json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=["sphere2500", "parking-garage", "torus3D"])
    parser.add_argument("--datasets", type=Path, default=Path(os.environ.get("PGO_DATASETS", REPO.parent / "shared"
                                                                                            / "datasets")))
    args = parser.parse_args(argv)
    print("| dataset | condition | " + " | ".join(SETTINGS) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in SETTINGS) + " |")
    for name in args.names:
        for load in (False, True):
            cells = [f"{iteration_ms(args.datasets / f'{name}.g2o', n, extra, load):.1f} ms"
                     for n, extra in SETTINGS.values()]
            print(f"| {name} | {'one CPU-bound process beside' if load else 'quiet'} | " + " | ".join(cells) + " |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
