"""``pgo-chordal experiment``: the paper's Section V sweep, Table II and Figs. 2-4 (+ Section V-D).

Without options it plans the paper's protocol: the seven Table II datasets under noise 3B,
10 realisations, odometry / spanning-tree / chordal initial guesses and the ground-truth
baseline, chordal and standard error, 100 GN iterations; Fig. 2a on s-man under 3A; Fig. 4 on
sph-b under 3A and 3B; the Section V-D variants on s-man under 3B (3 realisations).
``--quick`` is a small grid on tiny generated graphs. Results are cached per run under
``--out`` (re-running resumes), the table and figures go to ``--report-dir`` (default: ``--out``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace

from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.noise import TABLE_I
from pgo_chordal.experiments import datasets
from pgo_chordal.experiments.grid import (
    FIG4_EPSILONS,
    QUICK_CONFIG,
    ExperimentConfig,
    plan,
    result_blocks,
    run_sweep,
    summarise,
    unique_runs,
)
from pgo_chordal.experiments.report import write_report
from pgo_chordal.experiments.runs import RunContext


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _parts(option: str, text: str, count: int) -> list[str] | None:
    """``text`` split at ':' into ``count`` parts, or None for 'none'."""
    if text.lower() == "none":
        return None
    parts = text.split(":")
    if len(parts) != count or not all(parts):
        raise PgoError(f"{option}: expected {count} ':'-separated fields or none, got {text!r}")
    return parts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--datasets", type=_names, help="comma-separated Table II datasets "
                        f"(default: {','.join(datasets.TABLE_II_DATASETS)}; known: {', '.join(datasets.DATASETS)})")
    parser.add_argument("--noise", type=_names, help="comma-separated Table I configurations for the table "
                        f"(default 3B; known: {','.join(sorted(TABLE_I))})")
    parser.add_argument("--trials", type=int, help="noise realisations per dataset and noise (default 10)")
    parser.add_argument("--iterations", type=int, help="maximum GN iterations per run (default 100)")
    parser.add_argument("--solver", choices=["gn", "lm"], help="gn (default, the paper) or lm")
    parser.add_argument("--tolerance", type=float, help="early stop: relative chi2 change (default 1e-6)")
    parser.add_argument("--fig2", help="DATASET:NOISE of Fig. 2a (default s-man:3A; 'none' to skip)")
    parser.add_argument("--fig4", type=str, help="dataset of Fig. 4 (default sph-b; 'none' to skip)")
    parser.add_argument("--variants", type=str,
                        help="DATASET:NOISE:TRIALS of the Section V-D comparison (default s-man:3B:3; 'none')")
    parser.add_argument("--out", default="experiment-out", help="directory of the cached runs (default experiment-out)")
    parser.add_argument("--report-dir", help="where the table and figures go (default: --out)")
    parser.add_argument("--datasets-dir", help="directory of the real g2o benchmarks (default $PGO_DATASETS)")
    parser.add_argument("--scheduler", help="Dask scheduler address tcp://HOST:PORT (default: local process pool)")
    parser.add_argument("--workers", type=int, help="local pool size (default 2; 0 = in this process)")
    parser.add_argument("--relative-epsilon", type=float, metavar="FACTOR",
                        help="the chordal runs (all blocks but Fig. 4) use the relative floor with this factor "
                             "instead of the paper's epsilon (default: the paper's)")
    parser.add_argument("--quick", action="store_true", help="a small grid on tiny generated graphs (minutes)")
    parser.add_argument("--plan-only", action="store_true", help="print the number of runs and exit")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: write the report from the runs already cached under --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """The :class:`ExperimentConfig` the options describe (``--quick`` starts from the quick grid)."""
    config = QUICK_CONFIG if args.quick else ExperimentConfig()
    changes: dict = {}
    if args.datasets:
        changes["datasets"] = args.datasets
    if args.noise:
        changes["noises"] = args.noise
    if args.trials is not None:
        changes["trials"] = args.trials
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.solver:
        changes["algorithm"] = args.solver
    if args.tolerance is not None:
        changes["relative_tolerance"] = args.tolerance
    if args.fig2:
        fig2 = _parts("--fig2", args.fig2, 2)
        changes["fig2"] = None if fig2 is None else tuple(fig2)
    if args.fig4:
        epsilons = config.fig4[2] if config.fig4 else FIG4_EPSILONS
        changes["fig4"] = None if args.fig4.lower() == "none" else (args.fig4, ("3A", "3B"), epsilons)
    if args.variants:
        parts = _parts("--variants", args.variants, 3)
        changes["variants"] = None if parts is None else (parts[0], parts[1], int(parts[2]))
    if args.workers is not None:
        changes["workers"] = args.workers
    if args.relative_epsilon is not None:
        changes["relative_epsilon"] = args.relative_epsilon
    for noise in changes.get("noises", ()):
        if noise not in TABLE_I:
            raise PgoError(f"unknown noise {noise!r}; Table I has {', '.join(sorted(TABLE_I))}")
    return replace(config, **changes)


def command_line(config: ExperimentConfig, args: argparse.Namespace) -> str:
    """A command that plans exactly ``config`` (every option spelled out), for the report."""
    words = ["pgo-chordal", "experiment", "--datasets", ",".join(config.datasets), "--noise", ",".join(config.noises),
             "--trials", str(config.trials), "--iterations", str(config.iterations), "--solver", config.algorithm,
             "--tolerance", f"{config.relative_tolerance:g}",
             "--fig2", ":".join(config.fig2) if config.fig2 else "none",
             "--fig4", config.fig4[0] if config.fig4 else "none",
             "--variants", ":".join(map(str, config.variants)) if config.variants else "none",
             "--out", args.out]
    words += ["--relative-epsilon", f"{config.relative_epsilon:g}"] if config.relative_epsilon is not None else []
    words += ["--report-dir", args.report_dir] if args.report_dir else []
    words += ["--scheduler", args.scheduler] if args.scheduler else ["--workers", str(config.workers)]
    words += ["--quick"] if args.quick else []
    return " ".join(shlex.quote(w) for w in words)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    blocks = plan(config)
    specs = unique_runs(blocks)
    print(f"# {len(specs)} runs planned: " + ", ".join(f"{k} {len(v)}" for k, v in blocks.items()), file=sys.stderr)
    if args.plan_only:
        return 0
    context = RunContext(data_dir=args.datasets_dir, cache_dir=f"{args.out}/ground-truth")
    started = time.monotonic()
    results = run_sweep(specs, args.out, context, scheduler=args.scheduler, workers=config.workers,
                        progress=not args.no_progress, execute=not args.report_only)
    wall = time.monotonic() - started
    summary = summarise(blocks, results)
    command = command_line(config, args)
    notes = {"runs": summary.runs, "planned_runs_missing": summary.missing, "iterations": summary.iterations,
             "compute_seconds": round(summary.compute_seconds, 1), "wall_seconds_this_invocation": round(wall, 1),
             "blocks": summary.per_block, "scheduler": args.scheduler or f"local pool, {config.workers} workers",
             # relative_epsilon only when set: the summaries of the paper's runs stay what they were
             "config": {k: v for k, v in vars(config).items() if not (k == "relative_epsilon" and v is None)}}
    report = write_report(result_blocks(blocks, results), results, args.report_dir or args.out, command, notes)
    print(f"# report: {args.report_dir or args.out} ({', '.join(report['figures'].values())}); "
          f"{summary.runs} runs, {summary.iterations} iterations, {summary.compute_seconds:.0f} s of compute, "
          f"{wall:.0f} s wall", file=sys.stderr)
    return 0
