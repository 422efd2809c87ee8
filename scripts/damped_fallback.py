"""Does ``SolverOptions.damped_fallback`` help? Standard GN from far starts, with and without it.

36 starts: tinyGrid3D and smallGrid3D, rotations and positions perturbed at random (seeds 0-5, scales
0.5, 1 and 2: rad and m); per start the final standard chi2 and status of plain GN and of GN with the
damped fallback, 30 iterations each. docs/optima.md, "Damped fallback", tables the outcome.

    python scripts/damped_fallback.py [--datasets DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pgo_chordal.core import se3  # noqa: E402
from pgo_chordal.core.solver import Optimizer, SolverOptions  # noqa: E402
from pgo_chordal.io.g2o import read_g2o  # noqa: E402


def _verdict(plain, damped) -> str:
    """Fatal is worst; then a lower final chi2 (beyond 1e-6 relative); then converged beats max_iterations."""
    def rank(r):
        return (r.status == "fatal", round(np.log(r.final_chi2) / 1e-6) if r.final_chi2 > 0 else 0,
                r.status != "converged")

    a, b = rank(plain), rank(damped)
    return "equal" if a == b else ("better" if b < a else "worse")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", type=Path, default=Path(os.environ.get("PGO_DATASETS", REPO.parent / "shared"
                                                                                            / "datasets")))
    args = parser.parse_args(argv)
    outcome = {"better": 0, "worse": 0, "equal": 0}
    print("| dataset | seed | scale | plain GN | with the fallback | damped iterations |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ("tinyGrid3D", "smallGrid3D"):
        graph = read_g2o(args.datasets / f"{name}.g2o")
        for seed in range(6):
            rng = np.random.default_rng(seed)
            for scale in (0.5, 1.0, 2.0):
                R0 = graph.rotations @ se3.exp_so3(scale * rng.standard_normal((graph.num_vertices, 3)))
                t0 = graph.translations + scale * rng.standard_normal(graph.translations.shape)
                runs = [Optimizer(SolverOptions(error="standard", max_iterations=30, damped_fallback=damped)).optimize(
                    graph, R0, t0) for damped in (False, True)]
                plain, damped = runs
                verdict = _verdict(plain, damped)
                outcome[verdict] += 1
                print(f"| {name} | {seed} | {scale:g} | {plain.final_chi2:.6g} ({plain.status}) | "
                      f"{damped.final_chi2:.6g} ({damped.status}) | {len(damped.damped_iterations)} |", flush=True)
    print(f"\nwith the fallback: better {outcome['better']}, worse {outcome['worse']}, equal {outcome['equal']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
