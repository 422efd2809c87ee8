#!/usr/bin/env python3
"""Chordal vs standard optimum on the public benchmarks (writes docs/optima.md).

For each dataset: the standard optimum (standard GN, 30 iterations, from the file's
state), the chordal optimum (chordal GN, 100 iterations, from the standard optimum and
from the chordal initialisation, the default epsilon: relative, factor 1), both scored with the standard chi2,
their gap, and the ATE between the two solutions (rigid alignment, no scale).

Usage: python scripts/compare_optima.py [--datasets DIR] [--out docs/optima.md]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from pgo_chordal.core.initialization import chordal_initialization, odometry_initialization
from pgo_chordal.core.metrics import absolute_trajectory_error, standard_chi2
from pgo_chordal.core.solver import Optimizer, SolverOptions
from pgo_chordal.io.g2o import read_g2o

NAMES = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default=os.environ.get("PGO_DATASETS", "../shared/datasets"))
    parser.add_argument("--out", default="docs/optima.md")
    args = parser.parse_args()
    rows = []
    for name in NAMES:
        t0 = time.perf_counter()
        graph = read_g2o(Path(args.datasets) / f"{name}.g2o")
        standard = Optimizer(SolverOptions(error="standard", max_iterations=30))
        std_file = standard.optimize(graph)
        R0, t0_ = chordal_initialization(graph)
        std_cinit = standard.optimize(graph, R0, t0_)
        # the lower of the two standard GN runs is the reference (torus3D's file state leads GN to a worse minimum)
        std = min(std_file, std_cinit, key=lambda r: r.final_chi2)
        chordal = Optimizer(SolverOptions(error="chordal", max_iterations=100))
        from_std = chordal.optimize(graph, std.rotations, std.translations)
        from_init = chordal.optimize(graph, R0, t0_)
        gap = 100 * (from_std.final_chi2 / std.final_chi2 - 1)
        ate = absolute_trajectory_error(from_std.rotations, from_std.translations, std.rotations, std.translations)
        odo = standard_chi2(graph, *odometry_initialization(graph))
        rows.append((name, graph.num_vertices, graph.num_edges, std_file.final_chi2, std_cinit.final_chi2,
                     from_std.final_chi2, from_init.final_chi2, from_init.status, gap,
                     ate.position_rmse_m, ate.rotation_rmse_rad, odo, standard_chi2(graph, R0, t0_)))
        print(f"{name}: done in {time.perf_counter() - t0:.1f} s", flush=True)
    lines = [
        "# Chordal optimum vs standard optimum",
        "",
        "The chordal cost is a different function from the standard (g2o `EDGE_SE3:QUAT`) cost, so its",
        "minimiser, scored with the standard chi2, lies above the standard optimum (docs/design.md §3.4,",
        "the paper's Table II \"OPTIMUM\" columns). Produced by `python scripts/compare_optima.py`",
        "(`make optima`).",
        "",
        "* standard optimum: the lower of standard GN (30 iterations) from the file's vertex estimates and",
        "  from the chordal initialisation;",
        "* chordal optimum: chordal GN (the default epsilon: relative, factor 1; docs/defaults.md), 100 iterations "
        "max, from the standard optimum;",
        "* chordal from c-init: chordal GN from the chordal initialisation (the acceptance test asks this to",
        "  be within 1% of the chordal optimum);",
        "* gap: standard chi2 of the chordal optimum relative to the standard optimum;",
        "* ATE between solutions: chordal optimum vs standard optimum after rigid alignment.",
        "",
        "| dataset | vertices | edges | standard GN from file | standard GN from c-init | "
        "chordal optimum chi2 (reprojected) | "
        "chordal from c-init chi2 | status | gap | ATE pos [m] | ATE rot [rad] | odometry-init chi2 | c-init chi2 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.6e} | {r[4]:.6e} | {r[5]:.6e} | {r[6]:.6e} | {r[7]} | "
                     f"{r[8]:+.1f}% | {r[9]:.4f} | {r[10]:.5f} | {r[11]:.4e} | {r[12]:.4e} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
