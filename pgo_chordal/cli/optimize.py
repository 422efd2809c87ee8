"""``pgo-chordal optimize IN.g2o``: initialise and optimise a g2o pose graph.

With no flags it runs the default pipeline: the chordal initialisation, chordal Gauss-Newton into the
fallback), the relative epsilon; the first line says what ran.
``--init`` give the paper's single-error runs.

Prints a per-iteration table like g2o's (iteration, chi2, time, cumulative time); the
chi2 column is always the standard chi2 (for chordal runs: the chordal reprojected chi2),
the optimised error's own chi2 is shown beside it. ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from pgo_chordal.core.information import RelativeEpsilon
from pgo_chordal.core.initialization import (
    chordal_initialization,
    odometry_initialization,
    spanning_tree_initialization,
)
from pgo_chordal.core.solver import ALGORITHMS, ERRORS, Optimizer, SolverOptions, keep_freed_memory
from pgo_chordal.io.g2o import read_g2o, write_g2o

_DEFAULTS = SolverOptions()  # the library's defaults are the command's
DEFAULT_INIT = "chordal"  # the pipeline starts from the chordal initialisation (GTSAM's InitializePose3)

INITIALIZATIONS = {
    "none": None,
    "odometry": odometry_initialization,
    "spanning-tree": spanning_tree_initialization,
    "chordal": chordal_initialization,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="input .g2o file")
    parser.add_argument("-o", "--output", help="write the optimised graph to this .g2o file")
    parser.add_argument("--error", choices=ERRORS, default=_DEFAULTS.error,
                        help=f"error function (default: {_DEFAULTS.error}, the pipeline)")
    parser.add_argument("--solver", choices=ALGORITHMS, default=_DEFAULTS.algorithm,
                        help=f"gn or lm (default: {_DEFAULTS.algorithm})")
    parser.add_argument("--init", choices=list(INITIALIZATIONS), default=DEFAULT_INIT,
                        help=f"initial guess (default: {DEFAULT_INIT}; none = the file's vertex estimates)")
    parser.add_argument("--iterations", type=int, default=_DEFAULTS.max_iterations,
                        help=f"maximum iterations (default: {_DEFAULTS.max_iterations})")
    floor = parser.add_mutually_exclusive_group()
    floor.add_argument("--epsilon", type=float,
                       help="absolute floor of the projected 12x12 information (the paper's; default: the "
                            "relative floor)")
    floor.add_argument("--relative-epsilon", type=float, default=_DEFAULTS.epsilon.factor,
                       help="the relative floor's factor: times each edge's weakest measured singular value "
                            f"(default: {_DEFAULTS.epsilon.factor:g})")
    parser.add_argument("--damped-fallback", action="store_true",
                        help="a second Gauss-Newton step in a row that raises the cost is redone as an LM "
                             "iteration (default: every GN step is taken, as g2o does)")
    parser.add_argument("--finish-iterations", type=int, default=_DEFAULTS.finish_iterations,
                        help="maximum standard iterations after the chordal ones for --error chordal-then-standard "
                             f"(default: {_DEFAULTS.finish_iterations})")
    parser.add_argument("--g2o-compatible", action="store_true",
                        help="the standard error's increment exactly as g2o's (|dq| > 1: no rotation, not a half-turn)")
    parser.add_argument("--linear-solver", choices=["auto", "pardiso", "cholmod", "splu", "dense"],
                        default=_DEFAULTS.linear_solver)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def options_from(args: argparse.Namespace) -> SolverOptions:
    epsilon = args.epsilon if args.epsilon is not None else RelativeEpsilon(args.relative_epsilon)
    return SolverOptions(error=args.error, algorithm=args.solver, max_iterations=args.iterations,
                         epsilon=epsilon, finish_iterations=args.finish_iterations,
                         linear_solver=args.linear_solver, g2o_compatible=args.g2o_compatible,
                         damped_fallback=args.damped_fallback)


def describe(args: argparse.Namespace, options: SolverOptions) -> str:
    """What runs, in words (the first line of the output)."""
    epsilon = (f"epsilon {options.epsilon:g}" if not isinstance(options.epsilon, RelativeEpsilon)
               else f"relative epsilon {options.epsilon.factor:g}")
    solver = options.algorithm.upper() + (" (damped fallback)" if options.algorithm == "gn" and
                                           options.damped_fallback else "")
    if options.error == "chordal-then-standard":
        stages = (f"chordal {solver} into the basin, then standard {solver} until converged "
                  f"(at most {options.max_iterations} + {options.finish_iterations} iterations)")
    else:
        stages = f"{options.error} {solver} (at most {options.max_iterations} iterations)"
    default = " [the default pipeline]" if (args.init == DEFAULT_INIT and options == SolverOptions()) else ""
    return f"init {args.init}, {stages}, {epsilon}{default}"


def run(args: argparse.Namespace) -> int:
    options = options_from(args)
    keep_freed_memory()
    optimizer = Optimizer(options)
    t_load = time.perf_counter()
    graph = read_g2o(args.input)
    load_seconds = time.perf_counter() - t_load
    init_seconds = 0.0
    init = INITIALIZATIONS[args.init]
    if init is not None:
        t0 = time.perf_counter()
        graph.set_poses(*init(graph))
        init_seconds = time.perf_counter() - t0
    if not args.json:
        print(f"# {args.input}: {graph.num_vertices} vertices, {graph.num_edges} edges "
              f"(loaded in {load_seconds:.3f} s); initialisation {init_seconds:.3f} s")
        print(f"# {describe(args, options)}")
        print(f"{'iteration':>9} {'chi2':>16} {'error chi2':>16} {'time':>10} {'cumTime':>10}")
        cumulative = [0.0]

        def show(record) -> None:
            cumulative[0] += record.seconds
            print(f"{record.iteration:>9d} {record.chi2:>16.8e} {record.error_chi2:>16.8e} "
                  f"{record.seconds:>10.4f} {cumulative[0]:>10.4f}", flush=True)
    else:
        show = None
    result = optimizer.optimize(graph, callback=show)
    if args.output:
        write_g2o(graph.with_poses(result.rotations, result.translations), args.output)
    if args.json:
        summary = result.to_dict()
        summary.update({"input": args.input, "vertices": graph.num_vertices, "edges": graph.num_edges,
                        "init": args.init, "init_seconds": init_seconds, "load_seconds": load_seconds,
                        "pipeline": describe(args, options)})
        json.dump(summary, sys.stdout)
        print()
    else:
        print(f"# status: {result.status} ({result.message}); initial chi2 {result.initial_chi2:.8e}, "
              f"final chi2 {result.final_chi2:.8e}, linear solver {result.backend}")
    return 0 if result.status != "fatal" else 3
