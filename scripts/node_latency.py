"""Node latency: loop-closure-to-published-path latency of ``pgo_node`` on a ~2500-keyframe replay.

``python scripts/node_latency.py --out DIR [--extra-laps 2] [--py-spy SECONDS]``

1. Bag: the default simulated garage drive (:class:`pgo_chordal.sim.simulator.SimConfig`, seed 7) with
   ``--extra-laps`` ground-floor laps appended to its route, so that the node's keyframe policy
   (``config/pgo.yaml``: 0.3 m) makes about 2500 keyframes; written to ``DIR`` (not the repository).
2. Replays it with ``pgo-chordal replay --rate 1.0`` (real time) and ``--fast``
   (:func:`scripts.soak.run_replay`: RSS and ``/pgo_chordal/optimization`` observed from outside).
3. Reports, per mode, the node's own latency figures (summary ``latency_seconds``: from a loop
   closure's arrival in the callback to the publication of the path corrected with it) as p50 / p95 /
   max, the optimisation run times, and whether every message published was taken (no drop).
   The latency is split into its parts per optimisation: the run itself (``seconds`` of the record)
   and the rest (waiting for a running optimisation, snapshot, publishing path / markers).
4. ``--py-spy S``: ``py-spy record`` of the node for ``S`` seconds during the ``--profile-mode`` replay
   (default ``fast``, so the real-time figures are not measured under a profiler); collapsed stacks in
   ``DIR/profile.txt``, aggregated per function and thread into ``DIR/profile_top.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import soak  # scripts/soak.py, next to this file

TARGET_P95_MS = 150.0


def make_latency_bag(out: Path, extra_laps: int, seed: int = 7) -> tuple[Path, dict]:
    from pgo_chordal.cli.make_bag import write_run_bag
    from pgo_chordal.sim.simulator import SimConfig, simulate

    base = SimConfig()
    run = simulate(replace(base, route=tuple(base.route) + ("lap",) * extra_laps), seed)
    path = out / f"latency_laps{extra_laps}_s{seed}.mcap"
    write_run_bag(run, path)
    return path, {"path": str(path), "extra_laps": extra_laps, "seed": seed, "samples": run.num_samples,
                  "drive_seconds": (int(run.stamps_ns[-1]) - int(run.stamps_ns[0])) * 1e-9,
                  "loop_closures": len(run.loop_closures)}


def _py_spy(pid: int, seconds: float, out: Path) -> threading.Thread:
    def record() -> None:
        raw = out / "profile.txt"
        subprocess.run([str(Path(sys.executable).with_name("py-spy")), "record", "--pid", str(pid), "--duration",
                        str(int(seconds)), "--format", "raw", "--threads", "--output", str(raw), "--nonblocking"],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)

    thread = threading.Thread(target=record, daemon=True)
    thread.start()
    return thread


def profile_top(raw: Path, top: int = 25) -> dict:
    """Self and inclusive samples per function of ``py-spy --format raw`` collapsed stacks, per thread."""
    self_counts, inclusive, threads, total = Counter(), Counter(), Counter(), 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        n = int(count)
        frames = stack.split(";")
        total += n
        threads[frames[0]] += n
        self_counts[frames[-1]] += n
        for frame in set(frames[1:]):
            inclusive[frame] += n
    return {"samples": total, "threads": threads.most_common(),
            "self": self_counts.most_common(top), "inclusive": inclusive.most_common(top)}


def summarise(result: dict) -> dict:
    r = result["replay"]
    records = result["optimizations"]
    split = [(1e3 * rec["seconds"], lat) for rec in records for lat in rec["latency_ms"]]
    run_ms = np.array([s for s, _ in split])
    latency = np.array([lat for _, lat in split])
    return {"mode": r["mode"], "keyframes": r["keyframes"], "loop_closures_accepted": r["loop_closures_accepted"],
            "optimizations": r["optimizations"], "latency_ms_p50": r["latency_ms_p50"],
            "latency_ms_p95": r["latency_ms_p95"], "latency_ms_max": r["latency_ms_max"],
            "p95_within_target": r["latency_ms_p95"] is not None and r["latency_ms_p95"] <= TARGET_P95_MS,
            "optimization_ms_p50": float(np.median(1e3 * np.array(r["optimization_seconds"]))),
            "optimization_ms_p95": float(np.percentile(1e3 * np.array(r["optimization_seconds"]), 95)),
            "latency_minus_own_run_ms_p50": float(np.median(latency - run_ms)) if split else None,
            "latency_minus_own_run_ms_p95": float(np.percentile(latency - run_ms, 95)) if split else None,
            "no_drop": result["checks"]["no_drop"], "messages_published": r["messages_published"],
            "messages_taken": result["checks"]["messages_taken_last_diagnostics"],
            "play_wall_seconds": r["play_wall_seconds"], "ate_position_m_optimized": r.get("ate_position_m_optimized")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/pgo_latency"))
    parser.add_argument("--extra-laps", type=int, default=2)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--py-spy", type=float, default=0.0, metavar="SECONDS",
                        help="profile the node with py-spy for this long during the --profile-mode replay")
    parser.add_argument("--profile-mode", default="fast",
                        help="which mode py-spy profiles (default fast: the headline real-time run stays unprofiled)")
    parser.add_argument("--modes", default="1.0,fast", help="comma-separated: a rate or 'fast' (default 1.0,fast)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    bag, bag_info = make_latency_bag(args.out, args.extra_laps, args.seed)
    summaries = []
    for mode in args.modes.split(","):
        rate = None if mode == "fast" else float(mode)
        profiler = []
        on_node = None
        if args.py_spy > 0 and mode == args.profile_mode:
            def on_node(pid, profiler=profiler):
                profiler.append(_py_spy(pid, args.py_spy, args.out))
        result = soak.run_replay(bag, args.out, rate, 0.5, [], on_node=on_node)
        result["rss_fit"] = soak.fit_rss(result["samples"], 500)
        result["checks"] = soak.checks(result, result["samples"])
        name = "fast" if rate is None else f"rate{mode}"
        (args.out / f"latency_{name}.json").write_text(json.dumps(result, indent=1))
        summary = {"bag": bag_info, **summarise(result)}
        for thread in profiler:
            thread.join()
        if profiler and (args.out / "profile.txt").is_file():
            top = profile_top(args.out / "profile.txt")
            (args.out / "profile_top.json").write_text(json.dumps(top, indent=1))
            summary["profile"] = str(args.out / "profile_top.json")
        summaries.append(summary)
        print(json.dumps(summary, indent=1), flush=True)
    (args.out / "latency_summary.json").write_text(json.dumps(summaries, indent=1))
    return 0 if all(s["no_drop"] for s in summaries) else 1


if __name__ == "__main__":
    sys.exit(main())
