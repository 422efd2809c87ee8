"""The sweep: plan the paper's runs, execute them in parallel, cache every result as JSON.

Planning (:class:`ExperimentConfig`, :func:`plan`) builds four blocks of :class:`~.runs.RunSpec`:

* ``table``    Table II / Figs. 2b, 3: ``datasets x noises x trials x (ground truth + initial
  guesses) x errors``;
* ``fig2``     Fig. 2a: one dataset under one noise (the paper: sim-manhattan, 3A), same protocol;
* ``fig4``     Fig. 4: chordal runs from the ground truth for several ``epsilon``, one
  realisation, a near-spherical (3A) and a non-spherical (3B) noise, plus the standard baseline;
* ``variants`` Section V-D: every error function of :data:`.variants.VARIANTS` on one dataset.

Identical runs of different blocks are planned once (same cache key).

Execution (:func:`run_sweep`): every run is ``execute_run(spec, context)``, submitted either to
a local :class:`concurrent.futures.ProcessPoolExecutor` (default, 2 workers) or, given a
scheduler address ``tcp://HOST:PORT``, to a Dask ``distributed.Client`` -- the same function
through the same ``submit`` / ``as_completed`` loop, so the numbers do not depend on where a
run ran (only its timings do). Results are written by the submitting process, one JSON file a
run, ``<out>/runs/<label>_<key>.json``, atomically (write, then rename): an interrupted sweep
resumes with the runs that are missing. The real benchmarks' ground truth is computed once, in
the submitting process, before anything is submitted, and cached in ``<out>/ground-truth``
(workers read it; a worker that cannot see the directory recomputes the same numbers).
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.linear_solver import set_mkl_threads
from pgo_chordal.experiments import datasets
from pgo_chordal.experiments.runs import INITIALISATIONS, RunContext, RunSpec, execute_run
from pgo_chordal.experiments.variants import VARIANTS

__all__ = ["ExperimentConfig", "QUICK_CONFIG", "plan", "run_sweep"]

FIG4_EPSILONS = (1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run. ``None`` for ``fig2`` / ``fig4`` / ``variants`` leaves that block out."""

    datasets: tuple[str, ...] = datasets.TABLE_II_DATASETS
    noises: tuple[str, ...] = ("3B",)
    trials: int = 10
    iterations: int = 100
    algorithm: str = "gn"
    relative_tolerance: float = 1e-6
    initialisations: tuple[str, ...] = ("odometry", "spanning-tree", "chordal")
    errors: tuple[str, ...] = ("chordal", "standard")
    relative_epsilon: float | None = None  # set: the chordal runs of every block but Fig. 4 use the relative floor
    fig2: tuple[str, str] | None = ("s-man", "3A")
    fig4: tuple[str, tuple[str, ...], tuple[float, ...]] | None = ("sph-b", ("3A", "3B"), FIG4_EPSILONS)
    variants: tuple[str, str, int] | None = ("s-man", "3B", 3)  # dataset, noise, trials
    workers: int = 2

    def validate(self) -> None:
        for name in self.all_datasets():
            if name not in datasets.DATASETS:
                raise PgoError(f"unknown dataset {name!r}; known: {', '.join(datasets.DATASETS)}")
        if self.trials < 1:
            raise PgoError("trials must be >= 1")
        if self.iterations < 1:
            raise PgoError("iterations must be >= 1")
        for init in self.initialisations:
            if init not in INITIALISATIONS or init == "ground-truth":
                raise PgoError(f"unknown initial guess {init!r}")
        for error in self.errors:
            if error not in VARIANTS:
                raise PgoError(f"unknown error function {error!r}")

    def all_datasets(self) -> list[str]:
        names = list(self.datasets)
        names += [self.fig2[0]] if self.fig2 else []
        names += [self.fig4[0]] if self.fig4 else []
        names += [self.variants[0]] if self.variants else []
        return list(dict.fromkeys(names))


QUICK_CONFIG = ExperimentConfig(
    datasets=("tiny-sphere", "tiny-torus", "tiny-grid", "tiny-s-man"), noises=("3A", "3B"), trials=3, iterations=30,
    fig2=("tiny-s-man", "3A"), fig4=("tiny-sphere", ("3A", "3B"), (1e-6, 1e-3, 0.1, 1.0)),
    variants=("tiny-grid", "3B", 1))
"""``--quick``: tiny generated graphs, every block, a few minutes at most on two cores."""


def _protocol(config: ExperimentConfig, dataset: str, noise: str, realisations: Iterable[int],
              errors: Iterable[str]) -> Iterator[RunSpec]:
    base = RunSpec(dataset, noise, 0, "ground-truth", "chordal", iterations=config.iterations,
                   algorithm=config.algorithm, relative_tolerance=config.relative_tolerance)
    for realisation in realisations:
        for init in ("ground-truth", *config.initialisations):
            for error in errors:
                # the standard runs do not project information: they stay the same runs (and cache entries)
                relative = config.relative_epsilon if error != "standard" else None
                yield replace(base, realisation=realisation, init=init, error=error, relative_epsilon=relative)


def plan(config: ExperimentConfig) -> dict[str, list[RunSpec]]:
    """The runs of every block, by block name (``table``, ``fig2``, ``fig4``, ``variants``)."""
    config.validate()
    blocks: dict[str, list[RunSpec]] = {"table": [], "fig2": [], "fig4": [], "variants": []}
    # realisation-major: a sweep stopped part-way has whole realisations of every dataset
    for realisation in range(config.trials):
        for dataset in config.datasets:
            for noise in config.noises:
                blocks["table"] += _protocol(config, dataset, noise, [realisation], config.errors)
    if config.fig2:
        blocks["fig2"] += _protocol(config, *config.fig2, range(config.trials), config.errors)
    if config.fig4:
        dataset, noises, epsilons = config.fig4
        for noise in noises:
            base = RunSpec(dataset, noise, 0, "ground-truth", "standard", iterations=config.iterations,
                           algorithm=config.algorithm, relative_tolerance=config.relative_tolerance)
            blocks["fig4"].append(base)
            blocks["fig4"] += [replace(base, error="chordal", epsilon=float(eps)) for eps in epsilons]
    if config.variants:
        dataset, noise, trials = config.variants
        blocks["variants"] += _protocol(config, dataset, noise, range(trials), VARIANTS)
    return blocks


def unique_runs(blocks: dict[str, list[RunSpec]]) -> list[RunSpec]:
    """All runs of all blocks, each once (first occurrence order)."""
    seen: dict[str, RunSpec] = {}
    for specs in blocks.values():
        for spec in specs:
            seen.setdefault(spec.key, spec)
    return list(seen.values())


# --------------------------------------------------------------------------- progress
class _Progress:
    """tqdm when it is installed, else one self-overwriting line on stderr."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, done, enabled
        self.started = time.monotonic()
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                self._line()
            else:
                self._bar = tqdm(total=total, initial=done, unit="run", desc="pgo-chordal experiment",
                                 file=sys.stderr, dynamic_ncols=True)

    def update(self, label: str) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.set_postfix_str(label, refresh=False)
            self._bar.update(1)
        elif self.enabled:
            self._line(label)

    def _line(self, label: str = "") -> None:
        elapsed = time.monotonic() - self.started
        print(f"\r[{self.done}/{self.total}] runs done, {elapsed:.0f} s {label:<60.60}", end="", file=sys.stderr,
              flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            print(file=sys.stderr)


# --------------------------------------------------------------------------- execution
def _run_path(runs_dir: Path, spec: RunSpec) -> Path:
    return runs_dir / f"{spec.label}_{spec.key}.json"


def _write_json(path: Path, record: dict) -> None:
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    partial.write_text(json.dumps(record, indent=1, allow_nan=False), encoding="utf-8")
    os.replace(partial, path)


def _submitted(specs: list[RunSpec], context: RunContext, scheduler: str | None,
               workers: int) -> Iterator[tuple[RunSpec, dict]]:
    """``(spec, execute_run(spec, context))`` in completion order, on Dask or a local process pool."""
    if not specs:
        return
    if scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError as exc:
            raise PgoError("--scheduler needs Dask: pip install dask distributed") from exc
        client = Client(scheduler)
        try:
            futures = {client.submit(execute_run, spec, context, pure=False): spec for spec in specs}
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            client.close()
        return
    if workers <= 0:  # in-process, for debugging
        for spec in specs:
            yield spec, execute_run(spec, context)
        return
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, initializer=_one_mkl_thread) as pool:
        futures = {pool.submit(execute_run, spec, context): spec for spec in specs}
        for future in concurrent.futures.as_completed(futures):
            yield futures[future], future.result()


def _one_mkl_thread() -> None:
    # the pool's processes are the parallelism: with MKL's default (a thread per core) in every worker,
    # their spinning OpenMP threads would share the cores with each other's numpy work
    set_mkl_threads(1)


def run_sweep(specs: list[RunSpec], out_dir: str | os.PathLike, context: RunContext | None = None,
              scheduler: str | None = None, workers: int = 2, progress: bool = True,
              execute: bool = True) -> dict[str, dict]:
    """Execute every spec not yet cached under ``out_dir``; return all results by key.

    ``execute=False`` only reads the cache (the result then lacks the runs never made).
    """
    out = Path(out_dir)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    if context is None:
        context = RunContext(cache_dir=str(out / "ground-truth"))
    results: dict[str, dict] = {}
    pending: list[RunSpec] = []
    for spec in specs:
        path = _run_path(runs_dir, spec)
        if path.exists():
            record = json.loads(path.read_text(encoding="utf-8"))
            if record.get("key") == spec.key:
                results[spec.key] = record
                continue
        pending.append(spec)
    if not execute:
        return results
    for name in dict.fromkeys(spec.dataset for spec in pending):
        datasets.load(name, context.data_dir, context.cache_dir)  # ground truth computed once, here
    bar = _Progress(len(specs), len(results), progress)
    try:
        for spec, record in _submitted(pending, context, scheduler, workers):
            _write_json(_run_path(runs_dir, spec), record)
            results[spec.key] = record
            bar.update(spec.label)
    finally:
        bar.close()
    return results


def result_blocks(blocks: dict[str, list[RunSpec]], results: dict[str, dict]) -> dict[str, list[dict]]:
    """The results of each block, in plan order; planned runs missing from ``results`` are left out."""
    return {name: [results[spec.key] for spec in specs if spec.key in results] for name, specs in blocks.items()}


@dataclass
class SweepSummary:
    """What a sweep ran: counts and compute time, for the report."""

    runs: int = 0
    iterations: int = 0
    compute_seconds: float = 0.0
    per_block: dict = field(default_factory=dict)
    missing: int = 0


def summarise(blocks: dict[str, list[RunSpec]], results: dict[str, dict]) -> SweepSummary:
    summary = SweepSummary()
    for record in (results[spec.key] for spec in unique_runs(blocks) if spec.key in results):
        summary.runs += 1
        summary.iterations += len(record["seconds"])
        summary.compute_seconds += sum(record["seconds"]) + record["init_seconds"]
    summary.per_block = {name: len(specs) for name, specs in blocks.items()}
    summary.missing = sum(spec.key not in results for spec in unique_runs(blocks))
    return summary
