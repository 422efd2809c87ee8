"""Soak replay: a long simulated bag through the real ``pgo_node``, its memory and timing sampled.

``python scripts/soak.py --repeats R --out DIR [--rate X | --fast] [--figures DIR]``

1. **Bag.** :func:`pgo_chordal.sim.simulator.simulate` of the default garage with its route repeated
   ``R`` times (the route ends on the ground floor where it starts, so repeats join up), written
   with :func:`pgo_chordal.cli.make_bag.write_run_bag` to ``DIR/soak_R<R>_s<seed>.mcap``
   (kept out of the repository). The simulator's own keyframes, the candidates of its loop-closure
   detection, are ``--sim-keyframe-spacing`` (3 m) apart: its detection builds dense keyframe x
   keyframe matrices, so the default 1 m would need ~N^2 * 40 bytes on long drives. The closures
   are still rate-limited to one per ``loop_min_interval_s`` (3 s) of a revisit, as on the sample bag.
2. **Replay.** ``pgo-chordal replay BAG --fast --json`` (or ``--rate X``) as a subprocess on a
   private ``ROS_DOMAIN_ID``; the node is the replay's child, found with ``psutil``.
3. **Observation, from outside the node.** A sampler thread reads the node's RSS and its child
   processes' (``psutil``, ``VmRSS``: the refinement's process, ``refinement_process``) every
   ``--sample-period`` seconds, stamped with the newest ``/diagnostics`` of the node
   (keyframes, ``input_messages_taken``, optimisations, odometry history size). A subscriber takes
   every ``/pgo_chordal/optimization`` record (seconds, keyframes, edges, latencies of its loop closures).
4. **Result** (``DIR/soak.json``): the replay's JSON summary, the samples, the optimisation records,
   and the checks: ``no_drop`` (messages published == odometry + loop closures received by the node
   == messages it took), the fit ``RSS = a + b * keyframes`` (least squares over the samples with at
   least ``--fit-from`` keyframes) with its residuals, and the optimisation time per graph size.
   With ``--figures DIR``: ``soak_rss.png`` and ``soak_latency.png``.

The measurement is the node's whole process (interpreter, rclpy, Fast DDS, numpy): ``a`` is that
base, ``b`` the bytes per keyframe of everything that grows with the drive (graph, estimate, keyframe
stamps and odometry poses, and the odometry history of ~112 bytes per odometry sample, bounded by
``odometry_history_max_samples``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DOMAIN_RANGE = (221, 233)
"""Private domains of this script (replay draws from 120..219, the tests use 100..199)."""
NODE_MODULE = "pgo_chordal.node.pgo_node"


# =============================================================================== bag
def make_soak_bag(out: Path, repeats: int, seed: int, sim_keyframe_spacing: float = 3.0,
                  tiny: bool = False) -> tuple[Path, dict]:
    """Simulate the garage route ``repeats`` times and write the bag; returns its path and figures."""
    from pgo_chordal.cli.make_bag import write_run_bag
    from pgo_chordal.sim.simulator import TINY_CONFIG, SimConfig, simulate

    base = TINY_CONFIG if tiny else SimConfig()
    config = replace(base, route=tuple(base.route) * repeats, keyframe_spacing=sim_keyframe_spacing)
    started = time.monotonic()
    run = simulate(config, seed)
    path = out / f"soak_{'tiny_' if tiny else ''}R{repeats}_s{seed}.mcap"
    messages = write_run_bag(run, path)
    info = {"path": str(path), "repeats": repeats, "seed": seed, "tiny": tiny,
            "sim_keyframe_spacing_m": sim_keyframe_spacing, "samples": run.num_samples,
            "drive_seconds": (int(run.stamps_ns[-1]) - int(run.stamps_ns[0])) * 1e-9,
            "distance_m": float(run.distance[-1]), "loop_closures": len(run.loop_closures),
            "bag_messages": messages, "bag_bytes": path.stat().st_size,
            "generate_seconds": time.monotonic() - started}
    return path, info


# =============================================================================== observation
class NodeMonitor:
    """``/diagnostics`` and ``/pgo_chordal/optimization`` of the node, in a private rclpy context."""

    def __init__(self, node_name: str = "pgo_chordal") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("pgo_chordal_soak_monitor", context=self.context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self._lock = threading.Lock()
        self.latest: dict[str, str] = {}
        self.optimizations: list[dict] = []
        self._prefix = f"{node_name}:"
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos)
        # the node keeps its last 100 records for a late subscriber: matching after its first run loses none
        records = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(DiagnosticArray, f"/{node_name}/optimization", self._on_optimization, records)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="soak monitor", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.05)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name == f"{self._prefix} pose graph":
                with self._lock:
                    self.latest = {kv.key: kv.value for kv in status.values}

    def _on_optimization(self, msg) -> None:
        now = time.monotonic()
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            latencies = [float(x) for x in values.get("latency_ms", "").split(",") if x]
            record = {"wall_s": now, "sequence": int(values.get("sequence", -1)),
                      "seconds": float(values.get("seconds", "nan")),
                      "wall_seconds": float(values.get("wall_seconds", "nan")),
                      "keyframes": int(values.get("keyframes", 0)),
                      "edges": int(values.get("edges", 0)), "iterations": int(values.get("iterations", 0)),
                      "status": values.get("status", ""), "latency_ms": latencies,
                      "final_chi2": float(values.get("final_chi2", "nan")), "local": values.get("local", ""),
                      "active_vertices": values.get("active_vertices", ""),
                      "local_rounds": values.get("local_rounds", ""),
                      "local_tolerance": values.get("local_tolerance", ""),
                      "refinement": values.get("refinement", "") == "True"}
            with self._lock:
                self.optimizations.append(record)

    def snapshot(self) -> dict[str, str]:
        with self._lock:
            return dict(self.latest)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._executor.remove_node(self.node)
        self._executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


def _int(values: dict[str, str], key: str) -> int | None:
    text = values.get(key, "")
    return int(text) if text.lstrip("-").isdigit() else None


def _find_node(replay: subprocess.Popen):
    """The ``pgo_node`` child of the replay process (``None`` until it exists)."""
    import psutil

    try:
        for child in psutil.Process(replay.pid).children(recursive=True):
            try:
                if NODE_MODULE in " ".join(child.cmdline()):
                    return child
            except psutil.Error:
                continue
    except psutil.Error:
        return None
    return None


def sample_replay(replay: subprocess.Popen, monitor: NodeMonitor, period_s: float,
                  start: float, on_node=None) -> tuple[list[dict], int | None]:
    """RSS of the node (and its child processes') with its newest diagnostics every ``period_s`` until the replay
    exits (times from ``start``).

    ``on_node(pid)`` is called once, when the node process is found (e.g. to attach a profiler).
    """
    import psutil

    samples: list[dict] = []
    node, pid = None, None
    while replay.poll() is None:
        if node is None:
            node = _find_node(replay)
            if node is not None and pid is None:
                pid = node.pid
                if on_node is not None:
                    on_node(pid)
        if node is not None:
            try:
                rss = node.memory_info().rss
                if rss:  # and its own processes' (the refinement's, refinement_process)
                    for child in node.children(recursive=True):
                        with contextlib.suppress(psutil.Error):
                            rss += child.memory_info().rss
            except psutil.Error:  # the node has exited (shutdown): the replay is finishing
                rss = 0
            if rss == 0:  # gone, or a zombie not yet reaped (psutil reports 0 then): nothing to sample
                node = None
                time.sleep(period_s)
                continue
            diag = monitor.snapshot()
            if diag:
                samples.append({"wall_s": time.monotonic() - start, "rss_bytes": int(rss),
                                "keyframes": _int(diag, "keyframes"), "taken": _int(diag, "input_messages_taken"),
                                "optimizations": _int(diag, "optimizations"),
                                "odometry_history_samples": _int(diag, "odometry_history_samples"),
                                "optimization_running": diag.get("optimization_running") == "true"})
        time.sleep(period_s)
    return samples, pid


# =============================================================================== analysis
def fit_rss(samples: list[dict], fit_from_keyframes: int, published: int | None = None) -> dict:
    """Least squares ``RSS = a + b * keyframes`` over the samples with at least ``fit_from_keyframes``.

    With ``published`` (messages the replay sent), only samples while messages were still coming
    (``taken < published``): after that come the final optimisation and the shutdown, whose RSS
    (the allocator trimming, the summary being built) is not part of the steady state.
    """
    rows = [(s["keyframes"], s["rss_bytes"]) for s in samples
            if s["keyframes"] is not None and s["keyframes"] >= fit_from_keyframes
            and (published is None or (s["taken"] is not None and s["taken"] < published))]
    if len(rows) < 3:
        return {"samples": len(rows)}
    k, rss = np.array(rows, dtype=float).T
    A = np.stack([np.ones_like(k), k], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, rss, rcond=None)
    residual = rss - (a + b * k)
    return {"samples": len(rows), "from_keyframes": fit_from_keyframes, "a_bytes": float(a),
            "b_bytes_per_keyframe": float(b), "residual_rms_bytes": float(np.sqrt(np.mean(residual ** 2))),
            "residual_max_abs_bytes": float(np.max(np.abs(residual))),
            "rss_first_bytes": float(rss[0]), "rss_last_bytes": float(rss[-1]),
            "keyframes_first": int(k[0]), "keyframes_last": int(k[-1])}


def optimisation_table(records: list[dict], bins: int = 6) -> list[dict]:
    """Optimisation time and loop-closure latency per graph-size bin (equal keyframe ranges)."""
    if not records:
        return []
    k = np.array([r["keyframes"] for r in records], dtype=float)
    edges = np.linspace(k.min(), k.max() + 1, bins + 1)
    table = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = [r for r in records if lo <= r["keyframes"] < hi]
        if not inside:
            continue
        seconds = np.array([r["seconds"] for r in inside])
        latency = np.array([x for r in inside for x in r["latency_ms"]])
        table.append({"keyframes_from": int(lo), "keyframes_to": int(hi), "runs": len(inside),
                      "seconds_median": float(np.median(seconds)), "seconds_max": float(seconds.max()),
                      "iterations_median": float(np.median([r["iterations"] for r in inside])),
                      "latency_ms_p50": float(np.percentile(latency, 50)) if latency.size else None,
                      "latency_ms_p95": float(np.percentile(latency, 95)) if latency.size else None})
    return table


def checks(result: dict, samples: list[dict]) -> dict:
    """The soak's invariants: every message published was received and taken, RSS was sampled.

    ``taken`` is the node's own count (``input_messages_taken``) in its last ``/diagnostics``.
    """
    replay = result["replay"]
    received = (replay.get("odometry_received") or 0) + (replay.get("loop_closures_received") or 0)
    taken = _int(result.get("final_diagnostics") or {}, "input_messages_taken")
    if taken is None:
        taken = max((s["taken"] or 0 for s in samples), default=0)
    return {"messages_published": replay["messages_published"], "messages_received": received,
            "messages_taken_last_diagnostics": taken,
            "no_drop": replay["messages_published"] == received == taken,
            "rss_samples": len(samples)}


def plot(result: dict, directory: Path, prefix: str = "soak") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    samples = [s for s in result["samples"] if s["keyframes"] is not None]
    t = np.array([s["wall_s"] for s in samples])
    rss = np.array([s["rss_bytes"] for s in samples]) / 2**20
    k = np.array([s["keyframes"] for s in samples])
    fit = result["rss_fit"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    ax1.plot(t, rss, lw=1)
    ax1.set_xlabel("replay wall time [s]")
    ax1.set_ylabel("node RSS [MiB]")
    ax1b = ax1.twinx()
    ax1b.plot(t, k, color="tab:orange", lw=1)
    ax1b.set_ylabel("keyframes", color="tab:orange")
    ax1.set_title("RSS (blue) and keyframes (orange) over time")
    ax2.plot(k, rss, ".", ms=2, label="samples")
    if "a_bytes" in fit:
        kk = np.array([fit["from_keyframes"], k.max()])
        ax2.plot(kk, (fit["a_bytes"] + fit["b_bytes_per_keyframe"] * kk) / 2**20, "k--",
                 label=f"fit a={fit['a_bytes'] / 2**20:.0f} MiB + {fit['b_bytes_per_keyframe']:.0f} B/keyframe")
    ax2.set_xlabel("keyframes")
    ax2.set_ylabel("node RSS [MiB]")
    ax2.legend()
    ax2.set_title("RSS vs keyframes")
    fig.tight_layout()
    paths = [directory / f"{prefix}_rss.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    records = result["optimizations"]
    if records:
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
        wall = np.array([r["wall_s"] for r in records])
        ax1.plot(wall, [1e3 * r["seconds"] for r in records], ".", ms=3, label="optimisation run time")
        lat_t = [w for w, r in zip(wall, records) for _ in r["latency_ms"]]
        lat = [x for r in records for x in r["latency_ms"]]
        ax1.plot(lat_t, lat, "x", ms=3, label="loop closure -> path latency")
        ax1.set_xlabel("replay wall time [s]")
        ax1.set_ylabel("ms")
        ax1.set_yscale("log")
        ax1.legend()
        ax1.set_title("optimisation time and latency over time")
        ax2.plot([r["keyframes"] for r in records], [1e3 * r["seconds"] for r in records], ".", ms=3)
        ax2.set_xlabel("keyframes in the optimised graph")
        ax2.set_ylabel("optimisation run time [ms]")
        ax2.set_title("run time vs graph size")
        fig.tight_layout()
        paths.append(directory / f"{prefix}_latency.png")
        fig.savefig(paths[1], dpi=110)
        plt.close(fig)
    return paths


# =============================================================================== the run
def run_replay(bag: Path, out: Path, rate: float | None, sample_period_s: float, extra_args: list[str],
               timeout_s: float = 600.0, on_node=None) -> dict:
    """``pgo-chordal replay`` of ``bag`` observed from outside; returns replay JSON, samples, optimisations."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(random.Random(os.getpid() ^ time.time_ns()).randrange(*DOMAIN_RANGE))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    command = [sys.executable, "-m", "pgo_chordal.cli", "replay", str(bag), "--json", "--timeout", str(timeout_s),
               "--node-log", str(out / "node.log"), *(["--fast"] if rate is None else ["--rate", str(rate)]),
               *extra_args]
    monitor = NodeMonitor()
    started = time.monotonic()
    with open(out / "replay.stderr", "w") as stderr:
        replay = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=stderr, text=True)
        reader = threading.Thread(target=lambda: setattr(replay, "captured", replay.stdout.read()), daemon=True)
        reader.start()
        try:
            samples, pid = sample_replay(replay, monitor, sample_period_s, started, on_node)
        finally:
            if replay.poll() is None:
                replay.terminate()
            replay.wait()
            reader.join()
            time.sleep(0.3)  # the node's final /diagnostics (published at shutdown) may still be in flight
            final_diagnostics = monitor.snapshot()
            monitor.close()
    if replay.returncode not in (0, 3):
        raise RuntimeError(f"replay exited with {replay.returncode}: see {out / 'replay.stderr'}")
    optimizations = [{**r, "wall_s": r["wall_s"] - started} for r in monitor.optimizations]
    return {"command": command, "ros_domain_id": int(env["ROS_DOMAIN_ID"]), "node_pid": pid,
            "wall_seconds": time.monotonic() - started, "replay": json.loads(replay.captured),
            "samples": samples, "optimizations": optimizations, "final_diagnostics": final_diagnostics}


def soak(out: Path, repeats: int, seed: int = 7, rate: float | None = None, sample_period_s: float = 0.5,
         fit_from_keyframes: int = 500, figures: Path | None = None, tiny: bool = False,
         sim_keyframe_spacing: float = 3.0, extra_args: list[str] | None = None, bag: Path | None = None,
         prefix: str = "soak") -> dict:
    """Generate (unless ``bag`` is given), replay, observe and analyse; writes ``out/<prefix>.json``."""
    out.mkdir(parents=True, exist_ok=True)
    if bag is None:
        bag, bag_info = make_soak_bag(out, repeats, seed, sim_keyframe_spacing, tiny)
    else:
        bag_info = {"path": str(bag)}
    result = {"bag": bag_info, "mode": "fast" if rate is None else f"rate {rate:g}"}
    result.update(run_replay(bag, out, rate, sample_period_s, extra_args or []))
    result["rss_fit"] = fit_rss(result["samples"], fit_from_keyframes, result["replay"]["messages_published"])
    result["rss_final_bytes"] = result["samples"][-1]["rss_bytes"] if result["samples"] else None
    result["optimization_by_size"] = optimisation_table(result["optimizations"])
    result["checks"] = checks(result, result["samples"])
    wall = result["replay"]["play_wall_seconds"]
    result["rates"] = {"messages_per_second": result["replay"]["messages_published"] / wall,
                       "keyframes_per_second": (result["replay"]["keyframes"] or 0) / wall,
                       "optimizations_per_minute": 60.0 * (result["replay"]["optimizations"] or 0) / wall,
                       "optimization_duty_cycle": sum(result["replay"]["optimization_seconds"] or []) / wall}
    (out / f"{prefix}.json").write_text(json.dumps(result, indent=1))
    if figures is not None:
        result["figures"] = [str(p) for p in plot(result, figures, prefix)]
        (out / f"{prefix}.json").write_text(json.dumps(result, indent=1))
    return result


def report(result: dict) -> str:
    r, fit, c, rates = result["replay"], result["rss_fit"], result["checks"], result["rates"]
    lines = [f"bag: {result['bag']}",
             f"mode {result['mode']}: {r['messages_published']} messages in {r['play_wall_seconds']:.1f} s "
             f"({rates['messages_per_second']:.0f} msg/s, {rates['keyframes_per_second']:.1f} keyframes/s)",
             f"keyframes {r['keyframes']}, edges {r['edges']}, loop closures {r['loop_closures_accepted']}/"
             f"{r['loop_closures_received']}, optimisations {r['optimizations']} "
             f"({rates['optimizations_per_minute']:.1f}/min, duty cycle {rates['optimization_duty_cycle']:.2f})",
             f"no drop: {c['no_drop']} (published {c['messages_published']}, received {c['messages_received']}, "
             f"taken {c['messages_taken_last_diagnostics']}); RSS samples {c['rss_samples']}",
             f"latency p50/p95/max: {r['latency_ms_p50']} / {r['latency_ms_p95']} / {r['latency_ms_max']} ms",
             f"ATE odometry -> optimised: {r.get('ate_position_m_odometry')} -> {r.get('ate_position_m_optimized')} m"]
    if "a_bytes" in fit:
        mib = 2.0**20
        lines.append(f"RSS fit: {fit['a_bytes'] / mib:.1f} MiB + {fit['b_bytes_per_keyframe']:.0f} B/keyframe "
                     f"(residual rms {fit['residual_rms_bytes'] / mib:.2f} MiB, "
                     f"max {fit['residual_max_abs_bytes'] / mib:.2f} MiB over {fit['samples']} samples, "
                     f"{fit['keyframes_first']}..{fit['keyframes_last']} keyframes)")
    for row in result["optimization_by_size"]:
        lines.append(f"  keyframes {row['keyframes_from']:6d}-{row['keyframes_to']:6d}: {row['runs']:4d} runs, "
                     f"median {1e3 * row['seconds_median']:7.1f} ms (max {1e3 * row['seconds_max']:7.1f}), "
                     f"{row['iterations_median']:.0f} it, "
                     f"latency p50 {row['latency_ms_p50']} p95 {row['latency_ms_p95']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="garage route repetitions (default 20)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("/tmp/pgo_soak"), help="bag, JSON and logs (not the repo)")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, help="playback speed (default: --fast)")
    speed.add_argument("--fast", action="store_true", help="as fast as the node takes the messages (default)")
    parser.add_argument("--bag", type=Path, help="replay this bag instead of generating one")
    parser.add_argument("--tiny", action="store_true", help="the simulator's TINY_CONFIG garage (tests)")
    parser.add_argument("--sim-keyframe-spacing", type=float, default=3.0)
    parser.add_argument("--sample-period", type=float, default=0.5, help="RSS sampling period [s]")
    parser.add_argument("--fit-from", type=int, default=500, help="fit RSS over samples with >= this many keyframes")
    parser.add_argument("--figures", type=Path, help="write soak_rss.png / soak_latency.png here")
    parser.add_argument("--prefix", default="soak", help="JSON / figure file name prefix")
    parser.add_argument("--reanalyse", type=Path, metavar="JSON",
                        help="recompute fit, table and figures of a soak JSON (no replay)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="node parameter override passed to replay")
    args = parser.parse_args(argv)
    extra = [x for p in args.param for x in ("-p", p)]
    if args.reanalyse is not None:
        result = json.loads(args.reanalyse.read_text())
        result["rss_fit"] = fit_rss(result["samples"], args.fit_from, result["replay"]["messages_published"])
        result["optimization_by_size"] = optimisation_table(result["optimizations"])
        if args.figures is not None:
            result["figures"] = [str(p) for p in plot(result, args.figures, args.prefix)]
        args.reanalyse.write_text(json.dumps(result, indent=1))
        print(report(result))
        return 0
    result = soak(args.out, args.repeats, args.seed, args.rate, args.sample_period, args.fit_from, args.figures,
                  args.tiny, args.sim_keyframe_spacing, extra, args.bag, args.prefix)
    print(report(result))
    print(f"written: {args.out / (args.prefix + '.json')}")
    return 0 if result["checks"]["no_drop"] else 1


if __name__ == "__main__":
    sys.exit(main())
