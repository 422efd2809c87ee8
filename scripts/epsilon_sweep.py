"""How the chordal optimum depends on epsilon: the table of docs/defaults.md's "Epsilon" section.

Per dataset (the public g2o files in $PGO_DATASETS and the simulated garage graph behind
``bags/garage_sim.mcap``): the standard optimum (standard GN, then LM, from the chordal
initialisation: the lowest standard chi2 reached), then the chordal optimum (chordal GN from the
chordal initialisation, to convergence) scored with the standard chi2, relative to the standard
optimum, for the relative rule (the default), the absolute 0.1 and 1e-6, and a sweep of both rules.

    python scripts/epsilon_sweep.py [--datasets DIR] [--markdown FILE] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from doc_tables import replace_between  # noqa: E402

from pgo_chordal.core.graph import PoseGraph  # noqa: E402
from pgo_chordal.core.information import DEFAULT_EPSILON, RelativeEpsilon  # noqa: E402
from pgo_chordal.core.initialization import chordal_initialization  # noqa: E402
from pgo_chordal.core.solver import Optimizer, SolverOptions  # noqa: E402
from pgo_chordal.io.g2o import read_g2o  # noqa: E402

ABSOLUTE = (1.0, 0.1, 1e-2, 1e-3, 1e-4, 1e-6, 1e-8, 1e-10)
RELATIVE = (1.0, 0.5, 0.2, 1e-1, 1e-2, 1e-3, 1e-4, 1e-6)
DATASETS = ("tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D")
MARKER_BEGIN = "<!-- epsilon table: scripts/epsilon_sweep.py --markdown docs/defaults.md -->"
MARKER_END = "<!-- end of epsilon table -->"


def garage_graph() -> PoseGraph:
    from pgo_chordal.sim.simulator import SimConfig, graph_from_run, simulate

    return graph_from_run(simulate(SimConfig(), 7)).graph


def graphs(directory: Path) -> dict[str, PoseGraph]:
    found = {name: read_g2o(directory / f"{name}.g2o") for name in DATASETS if (directory / f"{name}.g2o").is_file()}
    found["garage (simulated)"] = garage_graph()
    return found


def standard_optimum(graph: PoseGraph, R0, t0) -> float:
    best = float("inf")
    for algorithm in ("gn", "lm"):
        result = Optimizer(SolverOptions(error="standard", algorithm=algorithm, max_iterations=100)).optimize(
            graph, R0, t0)
        if result.status != "fatal":
            best = min(best, result.final_chi2)
    return best


def chordal_optimum(graph: PoseGraph, R0, t0, epsilon) -> tuple[float, str]:
    result = Optimizer(SolverOptions(error="chordal", max_iterations=100, epsilon=epsilon)).optimize(graph, R0, t0)
    return result.final_chi2, result.status


def label(epsilon) -> str:
    return f"rel {epsilon.factor:g}" if isinstance(epsilon, RelativeEpsilon) else f"{epsilon:g}"


def sweep(name: str, graph: PoseGraph) -> dict:
    R0, t0 = chordal_initialization(graph)
    reference = standard_optimum(graph, R0, t0)
    row = {"dataset": name, "standard_optimum": reference, "ratios": {}}
    for epsilon in (*[RelativeEpsilon(r) for r in RELATIVE], *ABSOLUTE):
        t = time.perf_counter()
        chi2, status = chordal_optimum(graph, R0, t0, epsilon)
        row["ratios"][label(epsilon)] = {"ratio": chi2 / reference, "status": status,
                                         "seconds": time.perf_counter() - t}
        print(f"  {name} epsilon {label(epsilon)}: {chi2 / reference:.6f} ({status})", file=sys.stderr, flush=True)
    return row


def markdown(rows: list[dict], default: str) -> str:
    def cell(row, key):
        entry = row["ratios"][key]
        return f"{entry['ratio']:.4f}" + ("" if entry["status"] == "converged" else f" ({entry['status']})")

    lines = [f"| dataset | standard optimum (chi2) | default ({default}) | 0.1 | 1e-6 | best absolute "
             "| best relative |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        absolute = min((k for k in row["ratios"] if not k.startswith("rel")), key=lambda k: row["ratios"][k]["ratio"])
        relative = min((k for k in row["ratios"] if k.startswith("rel")), key=lambda k: row["ratios"][k]["ratio"])
        lines.append(f"| {row['dataset']} | {row['standard_optimum']:.6g} | {cell(row, default)} | "
                     f"{cell(row, '0.1')} | {cell(row, '1e-06')} | {cell(row, absolute)} ({absolute}) | "
                     f"{cell(row, relative)} ({relative}) |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", type=Path, default=Path(os.environ.get("PGO_DATASETS", REPO.parent / "shared"
                                                                                            / "datasets")))
    parser.add_argument("--markdown", type=Path, help="rewrite the table between the markers of this file")
    parser.add_argument("--json", type=Path, help="write the rows here")
    parser.add_argument("--from-json", type=Path, help="table the rows a previous run wrote with --json")
    args = parser.parse_args(argv)
    rows = json.loads(args.from_json.read_text()) if args.from_json else []
    for k, (name, graph) in enumerate(graphs(args.datasets).items() if not args.from_json else (), 1):
        print(f"[{k}] {name}: {graph.num_vertices} vertices, {graph.num_edges} edges", file=sys.stderr, flush=True)
        rows.append(sweep(name, graph))
    default = label(DEFAULT_EPSILON)
    table = markdown(rows, default)
    print(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.markdown:
        replace_between(args.markdown, MARKER_BEGIN, MARKER_END, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
