"""Loop-closure latency of the node at growing graph sizes, next to GTSAM iSAM2 on the same sequence.

``python scripts/node_bench.py --repeats R [R ...] --out DIR [--load] [--rate X] [-p NAME:=VALUE ...]
[--markdown FILE]``

For each soak bag (:func:`soak.make_soak_bag`: the simulated garage route driven ``R`` times; ``--repeats 10``
gives the 20 000-keyframe bag):

1. **The node.** ``pgo-chordal replay BAG --fast --settle --save-graph`` (:func:`soak.run_replay`: a real
   ``pgo_node`` process, DDS on a private domain). ``--settle`` waits after each loop closure until the node is
   idle, so every closure arrives while no optimisation runs and its latency -- from the node taking the message
   to the corrected path published -- is the *service time* (what a closure costs, not how long it queued).
   With ``--load`` a CPU-bound process (a Python busy loop) runs beside it for the whole replay. With ``--rate X``
   the bag plays at X times its recorded speed instead (``--rate 1``: real time, no settling), so a closure may
   arrive while a run is going and its latency includes the wait.
2. **iSAM2.** The node's own graph (``~/save_graph`` at the end) fed to ``gtsam.ISAM2`` (default parameters:
   relinearisation threshold 0.1, every 10th update) in the order the node built it: each keyframe with its
   odometry factor as one update, each loop closure as one update followed by ``calculateEstimate()``. The
   information is converted as ``pgo-chordal bench`` does (:func:`pgo_chordal.bench.workers.gtsam_information`);
   the gauge is a tight prior on the first keyframe. Its closure update and estimate times are measured in this
   process, with the same competing process when ``--load``.
3. **Chi2.** The standard chi2 of: the node's run at the last loop closure (the path it published), the
   refinement run after it (``idle_refinement``: one whole-graph step once the node is idle), the node's final
   graph (after the forced whole-graph ``~/optimize`` at the end of the replay), iSAM2's last estimate, and the
   batch optimum (the saved graph optimised from its estimate with the node's error, then scored with the
   standard chi2).

Printed and written (``DIR/node_bench.json``): per keyframe-count bin, the node's latency p50 / p95 / max and
iSAM2's update p50 / p95 and estimate p50, the chi2 of each against the batch optimum, and the node's memory
(its RSS and its child processes', sampled during the replay, fitted as ``a + b * keyframes``); and
``DIR/<bag>_<load>/optimizations.json``, every run's record (latencies, wall time, region).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for entry in (REPO, REPO / "scripts"):
    if str(entry) not in sys.path:
        sys.path.insert(0, str(entry))

import soak  # noqa: E402

BINS = 4


def busy_process() -> subprocess.Popen:
    """One CPU-bound process (a pure-Python loop: one core, no threads)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def isam2_sequence(graph) -> dict:
    """iSAM2 over ``graph`` in its edge order; per loop closure the update and estimate seconds and keyframes."""
    import gtsam

    from pgo_chordal.bench.workers import GAUGE_PRIOR_SIGMA, gtsam_information, gtsam_poses
    from pgo_chordal.core import se3
    from pgo_chordal.core.graph import EDGE_KIND_ODOMETRY

    information = gtsam_information(graph.information)
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    inserted = 0
    estimate_R, estimate_t = graph.rotations.copy(), graph.translations.copy()
    closures = []
    keyframe_seconds = []

    def factor(k: int):
        Z = gtsam.Pose3(gtsam.Rot3(graph.measurement_rotations[k]), graph.measurement_translations[k])
        return gtsam.BetweenFactorPose3(int(graph.edge_i[k]), int(graph.edge_j[k]), Z,
                                        gtsam.noiseModel.Gaussian.Information(information[k]))

    for k in range(graph.num_edges):
        i, j = int(graph.edge_i[k]), int(graph.edge_j[k])
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if inserted == 0:
            values.insert(0, gtsam.Pose3(gtsam.Rot3(estimate_R[0]), estimate_t[0]))
            factors.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(gtsam.Rot3(estimate_R[0]), estimate_t[0]),
                                               gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_PRIOR_SIGMA)))
            inserted = 1
        new_vertex = max(i, j) >= inserted
        # a new keyframe: composed from the previous one along this edge when it is its odometry
        while max(i, j) >= inserted:
            v = inserted
            if graph.edge_kinds[k] == EDGE_KIND_ODOMETRY and (i, j) == (v - 1, v):
                R, t = se3.compose(estimate_R[v - 1:v], estimate_t[v - 1:v], graph.measurement_rotations[k:k + 1],
                                   graph.measurement_translations[k:k + 1])
                estimate_R[v], estimate_t[v] = R[0], t[0]
            values.insert(v, gtsam.Pose3(gtsam.Rot3(estimate_R[v]), estimate_t[v]))
            inserted += 1
        factors.add(factor(k))
        a = time.perf_counter()
        isam.update(factors, values)
        b = time.perf_counter()
        if new_vertex:
            keyframe_seconds.append(b - a)
            continue
        result = isam.calculateEstimate()
        c = time.perf_counter()
        closures.append({"keyframes": inserted, "update_s": b - a, "estimate_s": c - b})
        R, t = gtsam_poses(result, inserted)
        estimate_R[:inserted], estimate_t[:inserted] = R, t
    R, t = gtsam_poses(isam.calculateEstimate(), inserted)
    return {"closures": closures, "keyframe_update_s_median": float(np.median(keyframe_seconds)),
            "rotations": R, "translations": t}


def bins_of(keyframes: np.ndarray, bins: int = BINS) -> np.ndarray:
    return np.linspace(0, keyframes.max() + 1, bins + 1)


def per_bin(edges: np.ndarray, keyframes: np.ndarray, values: np.ndarray, quantiles=(50, 95, 100)) -> list:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = values[(keyframes >= lo) & (keyframes < hi)]
        rows.append([float(np.percentile(inside, q)) if inside.size else None for q in quantiles])
    return rows


def node_latencies(optimizations: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``(keyframes, latency ms)`` of every loop closure of the node's optimisation records."""
    keyframes = [r["keyframes"] for r in optimizations for _ in r["latency_ms"]]
    latency = [x for r in optimizations for x in r["latency_ms"]]
    return np.array(keyframes, dtype=float), np.array(latency, dtype=float)


def batch_optimum(graph) -> float:
    """The standard chi2 at the optimum of the node's error (its defaults, no kernel) from the graph's estimate."""
    from dataclasses import replace

    from pgo_chordal.backend.config import BackendConfig
    from pgo_chordal.core.metrics import standard_chi2
    from pgo_chordal.core.solver import Optimizer

    options = replace(BackendConfig().solver_options(), max_iterations=100, relative_chi2_tolerance=1e-12,
                      robust_kernel="none")
    result = Optimizer(options).optimize(graph)
    return standard_chi2(graph, result.rotations, result.translations)


def run_one(bag: Path, out: Path, load: bool, params: list[str], rate: float | None = None) -> dict:
    from pgo_chordal.core.metrics import standard_chi2
    from pgo_chordal.io.g2o import read_g2o

    out.mkdir(parents=True, exist_ok=True)
    graph_dir = out / "graph"
    extra = [*(["--settle"] if rate is None else []), "--save-graph", str(graph_dir),
             *[x for p in params for x in ("-p", p)]]
    hog = busy_process() if load else None
    try:
        replay = soak.run_replay(bag, out, rate, 1.0, extra, timeout_s=3600.0 if rate is None else 36000.0)
        graph = read_g2o(graph_dir / "graph.g2o")
        print(f"# {bag.name}: node done ({graph.num_vertices} keyframes); iSAM2 ...", file=sys.stderr, flush=True)
        isam = isam2_sequence(graph)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    # every run's record (its closures' latencies, wall time, region), for a closer look than the bins
    (out / "optimizations.json").write_text(json.dumps(replay["optimizations"]))
    keyframes, latency = node_latencies(replay["optimizations"])
    isam_k = np.array([c["keyframes"] for c in isam["closures"]], dtype=float)
    update_ms = 1e3 * np.array([c["update_s"] for c in isam["closures"]])
    estimate_ms = 1e3 * np.array([c["estimate_s"] for c in isam["closures"]])
    edges = bins_of(np.concatenate([keyframes, isam_k]))
    records = [r for r in replay["optimizations"] if r["latency_ms"]]
    refined = [r for r in replay["optimizations"]
               if records and r["sequence"] > records[-1]["sequence"] and r.get("refinement")]
    best = batch_optimum(graph)
    return {
        "bag": str(bag), "load": load, "params": params, "rate": rate, "keyframes": graph.num_vertices,
        "loop_closures_node": int(latency.size), "loop_closures_isam2": int(isam_k.size),
        "no_drop": replay["replay"]["messages_published"] == replay["replay"]["odometry_received"]
        + replay["replay"]["loop_closures_received"],
        "bins": edges.tolist(),
        "node_latency_ms": per_bin(edges, keyframes, latency),
        "node_latency_all_ms": per_bin(edges[[0, -1]], keyframes, latency)[0],
        "isam2_update_ms": per_bin(edges, isam_k, update_ms),
        "isam2_estimate_ms": per_bin(edges, isam_k, estimate_ms),
        "node_local_runs": sum(1 for r in replay["optimizations"] if r.get("local") == "True"),
        "node_runs": len(replay["optimizations"]),
        "node_refinements": sum(1 for r in replay["optimizations"] if r.get("refinement")),
        "chi2": {"batch_optimum": best,
                 "node_after_last_closure": float(records[-1]["final_chi2"]) if records else None,
                 "node_after_its_refinement": float(refined[0]["final_chi2"]) if refined else None,
                 "node_final": standard_chi2(graph, graph.rotations, graph.translations),
                 "isam2_final": standard_chi2(graph, isam["rotations"], isam["translations"])},
        "isam2_keyframe_update_ms_median": 1e3 * isam["keyframe_update_s_median"],
        "replay_wall_s": replay["wall_seconds"],
        # the node's RSS against its keyframes while messages were coming (soak.fit_rss: RSS = a + b * keyframes)
        "rss_fit": soak.fit_rss(replay["samples"], 500, replay["replay"]["messages_published"]),
    }


def markdown(results: list[dict]) -> str:
    def f(x):
        return "—" if x is None else f"{x:.1f}"

    lines = ["| bag | load | keyframes | node latency p50 / p95 / max [ms] | iSAM2 update p50 / p95 [ms] | "
             "iSAM2 estimate p50 [ms] | node p95 / (iSAM2 p95 + estimate) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for k, (lo, hi) in enumerate(zip(r["bins"][:-1], r["bins"][1:])):
            node, upd, est = r["node_latency_ms"][k], r["isam2_update_ms"][k], r["isam2_estimate_ms"][k]
            ratio = (node[1] / (upd[1] + est[0]) if None not in (node[1], upd[1], est[0]) else None)
            lines.append(f"| {Path(r['bag']).stem} | {'1 busy process' if r['load'] else 'quiet'} | "
                         f"{lo:.0f}–{hi:.0f} | {f(node[0])} / {f(node[1])} / {f(node[2])} | "
                         f"{f(upd[0])} / {f(upd[1])} | "
                         f"{f(est[0])} | {'—' if ratio is None else f'{ratio:.1f}x'} |")
    lines += ["", "| bag | load | replay | loop closures | node latency over all closures p50 / p95 / max [ms] |",
              "| --- | --- | --- | --- | --- |"]
    for r in results:
        every, rate = r["node_latency_all_ms"], r.get("rate")
        replay = "fast, settled" if rate is None else f"rate {rate:g}"
        lines.append(f"| {Path(r['bag']).stem} | {'1 busy process' if r['load'] else 'quiet'} | {replay} | "
                     f"{r['loop_closures_node']} | {f(every[0])} / {f(every[1])} / {f(every[2])} |")
    lines += ["", "| bag | load | batch optimum chi2 | node after the last closure | its refinement | node final | "
              "iSAM2 final |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        c = r["chi2"]
        rel = {k: ("—" if c.get(k) is None else f"{c[k]:.6f} ({100 * (c[k] / c['batch_optimum'] - 1):+.4f}%)")
               for k in ("node_after_last_closure", "node_after_its_refinement", "node_final", "isam2_final")}
        lines.append(f"| {Path(r['bag']).stem} | {'1 busy process' if r['load'] else 'quiet'} | "
                     f"{c['batch_optimum']:.6f} | {rel['node_after_last_closure']} | "
                     f"{rel['node_after_its_refinement']} | {rel['node_final']} | "
                     f"{rel['isam2_final']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, nargs="+", default=[3, 10], help="soak route repetitions per bag")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("/tmp/pgo_node_bench"))
    parser.add_argument("--bag", type=Path, action="append", default=[], help="use these bags instead")
    parser.add_argument("--load", choices=("quiet", "busy", "both"), default="both")
    parser.add_argument("--rate", type=float, help="play at this speed (1: real time) instead of --fast --settle")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE")
    parser.add_argument("--markdown", type=Path, help="also write the tables here")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    bags = list(args.bag)
    if not bags:
        for repeats in args.repeats:
            existing = args.out / f"soak_R{repeats}_s{args.seed}.mcap"
            bags.append(existing if existing.exists() else soak.make_soak_bag(args.out, repeats, args.seed)[0])
    loads = {"quiet": [False], "busy": [True], "both": [False, True]}[args.load]
    results = []
    for bag in bags:
        for load in loads:
            print(f"# {bag.name}, {'one busy process' if load else 'quiet'} ...", file=sys.stderr, flush=True)
            results.append(run_one(bag, args.out / f"{bag.stem}_{'busy' if load else 'quiet'}", load, args.param,
                                   args.rate))
            (args.out / "node_bench.json").write_text(json.dumps(results, indent=1))
    table = markdown(results)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
