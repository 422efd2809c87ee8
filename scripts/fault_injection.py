"""Fault injection: a front-end of our own attacks ``pgo_node`` (real processes, real DDS) and the results are tabled.

Three drives (:data:`DRIVES`): the simulator's figure-eight (:data:`pgo_chordal.sim.simulator.FIGURE_EIGHT_CONFIG`:
three laps, 301 m, 20 Hz drifting odometry, about 60 correct loop closures; most scenarios), the garage of
the sample bag (``bags/garage_sim.mcap``'s simulation) and a long figure-eight (nine laps, 311 s, about 240
closures) for the bursts. Each scenario changes what the front-end sends (:data:`SCENARIOS`), writes it as a
bag and plays it through ``pgo-chordal replay`` (flow-controlled, so the bag order is the arrival order,
unless the scenario says otherwise); the row reports whether the node stayed alive, its counters and the
ATE of the optimised path against the ground truth, next to its reference run's (the clean, paced run of
the same drive).

    python scripts/fault_injection.py --out out/fault_injection [--scenarios clean,big_covariance] [--markdown F]

``--markdown FILE`` rewrites the table between the ``fault-injection`` markers of FILE (docs/reliability.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from doc_tables import replace_between  # noqa: E402

from msg_adapters.bag import BagWriter  # noqa: E402
from msg_adapters.loop_closure import loop_closure_message  # noqa: E402
from msg_adapters.odometry import odometry_message  # noqa: E402
from pgo_chordal.core import se3  # noqa: E402
from pgo_chordal.sim.simulator import FIGURE_EIGHT_CONFIG, SimConfig, SimulatedRun, simulate  # noqa: E402

SEED = 11
# name -> (simulation, seed); "garage" is the sample bag's (pgo-chordal make-bag: SimConfig(), seed 7)
DRIVES: dict[str, tuple[SimConfig, int]] = {
    "eight": (FIGURE_EIGHT_CONFIG, SEED),
    "garage": (SimConfig(), 7),
    "long": (dataclasses.replace(FIGURE_EIGHT_CONFIG, route=("eight",) * 9), SEED),
}
ODOM, LOOP, TRUTH = "/odom", "/loop_closure", "/ground_truth"
TYPES = {ODOM: "nav_msgs/msg/Odometry", LOOP: "geometry_msgs/msg/PoseWithCovarianceStamped",
         TRUTH: "nav_msgs/msg/Odometry"}
MARKER_BEGIN = "<!-- fault-injection table: scripts/fault_injection.py --markdown docs/reliability.md -->"
MARKER_END = "<!-- end of fault-injection table -->"


@dataclass
class Message:
    topic: str
    stamp_ns: int  # log time: the bag's (and the replay's) order
    msg: object


@dataclass(frozen=True)
class Scenario:
    name: str
    sent: str  # what the front-end sends, in words
    build: Callable[[SimulatedRun], list[Message]]
    replay_args: tuple[str, ...] = ("--fast",)
    wrong_fraction: float = 0.0
    drive: str = "eight"  # a key of DRIVES
    reference: str = "clean"  # the scenario whose ATE this one's is compared with


# ------------------------------------------------------------------------------------------ messages
@lru_cache(maxsize=4)
def drive(wrong_fraction: float = 0.0, seed: int | None = None, name: str = "eight") -> SimulatedRun:
    config, default_seed = DRIVES[name]
    return simulate(dataclasses.replace(config, wrong_loop_closure_fraction=wrong_fraction),
                    default_seed if seed is None else seed)


def odometry_messages(run: SimulatedRun, R=None, t=None) -> list[Message]:
    R = run.odom_R if R is None else R
    t = run.odom_t if t is None else t
    cov = run.odom_pose_covariance
    return [Message(ODOM, int(s), odometry_message(int(s), R[k], t[k], "odom", "base_link", cov[k]))
            for k, s in enumerate(run.stamps_ns.tolist())]


def truth_messages(run: SimulatedRun) -> list[Message]:
    return [Message(TRUTH, int(s), odometry_message(int(s), run.gt_R[k], run.gt_t[k], "world", "base_link"))
            for k, s in enumerate(run.stamps_ns.tolist())]


def loop_messages(run: SimulatedRun, covariances=None, publish_offset_ns: int = 0) -> list[Message]:
    loops = run.loop_closures
    covariances = loops.covariance_standard if covariances is None else covariances
    return [Message(LOOP, int(loops.publish_stamp_ns[m]) + publish_offset_ns,
                    loop_closure_message(int(loops.stamp_i_ns[m]), int(loops.stamp_j_ns[m]), loops.R[m], loops.t[m],
                                         covariances[m], "base_link"))
            for m in range(len(loops))]


def in_order(*groups: list[Message]) -> list[Message]:
    """By log time; at equal times odometry and truth before loop closures (as make-bag writes them)."""
    rank = {ODOM: 0, TRUTH: 1, LOOP: 2}
    return sorted((m for g in groups for m in g), key=lambda m: (m.stamp_ns, rank[m.topic]))


def clean(run: SimulatedRun) -> list[Message]:
    return in_order(odometry_messages(run), truth_messages(run), loop_messages(run))


def big_covariance(run: SimulatedRun) -> list[Message]:
    """One correct loop closure (the middle one) claims variance 1e6 on every axis."""
    cov = run.loop_closures.covariance_standard.copy()
    cov[len(cov) // 2] = np.eye(6) * 1e6
    return in_order(odometry_messages(run), truth_messages(run), loop_messages(run, cov))


def planar_covariance(run: SimulatedRun) -> list[Message]:
    """One correct loop closure (the middle one) claims variance 1e4 on z, roll and pitch, as a 2-D front-end
    does for the axes it does not observe."""
    cov = run.loop_closures.covariance_standard.copy()
    m = len(cov) // 2
    for k in (2, 3, 4):
        cov[m, k, :] = cov[m, :, k] = 0.0
        cov[m, k, k] = 1e4 if k == 2 else 1e4 / 4  # standard parametrisation: q_v ~ rot / 2
    return in_order(odometry_messages(run), truth_messages(run), loop_messages(run, cov))


def odometry_reset(run: SimulatedRun) -> list[Message]:
    """Half-way the front-end restarts: odometry continues from the identity."""
    k0 = run.num_samples // 2
    R, t = run.odom_R.copy(), run.odom_t.copy()
    Ri, ti = se3.inverse(R[k0], t[k0])
    R[k0:], t[k0:] = se3.compose(Ri, ti, R[k0:], t[k0:])
    return in_order(odometry_messages(run, R, t), truth_messages(run), loop_messages(run))


def odometry_spike(run: SimulatedRun) -> list[Message]:
    """One odometry message, a third of the way, 50 m off; the next one is right again."""
    t = run.odom_t.copy()
    t[run.num_samples // 3] += np.array([50.0, 0.0, 0.0])
    return in_order(odometry_messages(run, None, t), truth_messages(run), loop_messages(run))


def closures_early(run: SimulatedRun) -> list[Message]:
    """Every loop closure arrives 0.5 s before the odometry of its t_j (its front-end is faster)."""
    latency = run.loop_closures.publish_stamp_ns - run.loop_closures.stamp_j_ns
    return in_order(odometry_messages(run), truth_messages(run),
                    loop_messages(run, publish_offset_ns=-int(latency.max()) - 500_000_000))


def duplicated_closure(run: SimulatedRun) -> list[Message]:
    """The middle loop closure is sent 20 times."""
    loops = loop_messages(run)
    middle = loops[len(loops) // 2]
    return in_order(odometry_messages(run), truth_messages(run), loops, [middle] * 19)


def malformed(run: SimulatedRun) -> list[Message]:
    """Every 40th odometry message and every 5th loop closure is sent a second time, broken one way each
    (NaN, Inf, a zero or non-unit quaternion, a non-symmetric, negative or all-zero covariance, an empty
    frame): each must be rejected with its reason, the good copy taken."""
    def break_pose(pose, k: int) -> None:
        kind = k % 8
        if kind == 0:
            pose.pose.position.x = float("nan")
        elif kind == 1:
            pose.pose.orientation.w = float("inf")
        elif kind == 2:
            pose.pose.orientation.x = pose.pose.orientation.y = pose.pose.orientation.z = 0.0
            pose.pose.orientation.w = 0.0
        elif kind == 3:
            pose.pose.orientation.w *= 1.5
        elif kind == 4:
            cov = list(pose.covariance)
            cov[1] += 1.0
            pose.covariance = cov
        elif kind == 5:
            pose.covariance = [-abs(c) for c in pose.covariance]
        elif kind == 6:
            pose.covariance = [0.0] * 36
        else:
            pose.pose.position.y = float("-inf")

    broken = []
    for k, m in enumerate(odometry_messages(run)[5::40]):
        break_pose(m.msg.pose, k)
        broken.append(m)
    for k, m in enumerate(loop_messages(run)[::5]):
        break_pose(m.msg.pose, k)
        if k % 4 == 3:
            m.msg.header.frame_id = ""
        broken.append(m)
    return in_order(odometry_messages(run), truth_messages(run), loop_messages(run), broken)


def backwards_stamps(run: SimulatedRun) -> list[Message]:
    """Every 50th odometry message is followed by a copy of the one 10 before it (a stamp going backwards)."""
    odometry = odometry_messages(run)
    stale = [Message(ODOM, odometry[k].stamp_ns, odometry[k - 10].msg) for k in range(50, len(odometry), 50)]
    return in_order(odometry, truth_messages(run), loop_messages(run), stale)


def duplicated_stamps(run: SimulatedRun) -> list[Message]:
    """Every 50th odometry message is sent twice."""
    odometry = odometry_messages(run)
    return in_order(odometry, truth_messages(run), loop_messages(run), odometry[::50])


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("clean", "the drive as it is", clean),
    Scenario("wrong_10", "10% of the loop closures wrong (metres, tens of degrees off)", clean, wrong_fraction=0.1),
    Scenario("wrong_30", "30% of the loop closures wrong", clean, wrong_fraction=0.3),
    Scenario("big_covariance", "one correct loop closure with variance 1e6 on every axis", big_covariance),
    Scenario("planar_covariance", "one correct loop closure with variance 1e4 on z, roll, pitch", planar_covariance),
    Scenario("odometry_reset", "odometry restarts at the identity half-way", odometry_reset),
    Scenario("odometry_spike", "one odometry message 50 m off", odometry_spike),
    Scenario("closures_early", "every loop closure 0.5 s before the odometry of its t_j", closures_early),
    Scenario("duplicated_closure", "one loop closure sent 20 times", duplicated_closure),
    Scenario("burst_10x", "the drive published at 10x real time, no flow control", clean, ("--rate", "10")),
    Scenario("burst_100x", "the drive published at 100x real time, no flow control", clean, ("--rate", "100")),
    Scenario("burst_max", "the drive published as fast as the publishers go, no flow control", clean,
             ("--rate", "max")),
    Scenario("burst_max_early", "as fast as possible, every closure 0.5 s before the odometry of its t_j",
             closures_early, ("--rate", "max")),
    Scenario("malformed", "every 40th odometry message and every 5th loop closure also sent broken (NaN, Inf, "
             "bad quaternion, bad covariance, empty frame)", malformed),
    Scenario("backwards_stamps", "every 50th odometry message followed by a stale one (stamp going back)",
             backwards_stamps),
    Scenario("duplicated_stamps", "every 50th odometry message sent twice", duplicated_stamps),
    Scenario("garage_paced", "the sample bag's drive, flow-controlled", clean, drive="garage",
             reference="garage_paced"),
    Scenario("garage_burst_10x", "the sample bag's drive at 10x, no flow control", clean, ("--rate", "10"),
             drive="garage", reference="garage_paced"),
    Scenario("garage_burst_100x", "the sample bag's drive at 100x, no flow control", clean, ("--rate", "100"),
             drive="garage", reference="garage_paced"),
    Scenario("garage_early_100x", "the sample bag's drive at 100x, every closure 0.5 s early", closures_early,
             ("--rate", "100"), drive="garage", reference="garage_paced"),
    Scenario("long_paced", "a 311 s drive (nine figure-eight laps), flow-controlled", clean, drive="long",
             reference="long_paced"),
    Scenario("long_burst_10x", "the 311 s drive at 10x, no flow control", clean, ("--rate", "10"), drive="long",
             reference="long_paced"),
    Scenario("long_burst_100x", "the 311 s drive at 100x, no flow control", clean, ("--rate", "100"),
             drive="long", reference="long_paced"),
    Scenario("long_early_10x", "the 311 s drive at 10x, every closure 0.5 s early", closures_early,
             ("--rate", "10"), drive="long", reference="long_paced"),
    Scenario("long_early_100x", "the 311 s drive at 100x, every closure 0.5 s early", closures_early,
             ("--rate", "100"), drive="long", reference="long_paced"),
)}


def reset_reference_factor(seed: int = SEED) -> float:
    """ATE of the drive's offline optimum with the reset junction's odometry edge unknown, over the clean one's.

    What "a run where the reset segment is known" can reach: the simulator's keyframe graph optimised
    (chordal GN, the node's epsilon rule) with and without the odometry edge across the reset sample.
    """
    from pgo_chordal.backend.config import BackendConfig
    from pgo_chordal.core.graph import EDGE_KIND_ODOMETRY, PoseGraph
    from pgo_chordal.core.metrics import absolute_trajectory_error
    from pgo_chordal.core.solver import Optimizer, SolverOptions
    from pgo_chordal.sim.simulator import graph_from_run

    run = drive(0.0, seed)
    sim = graph_from_run(run)
    g = sim.graph
    junction = int(np.searchsorted(sim.sample_indices, run.num_samples // 2)) - 1  # edge (junction, junction+1)
    keep = ~((g.edge_kinds == EDGE_KIND_ODOMETRY) & (g.edge_i == junction))
    options = SolverOptions(error="chordal", epsilon=BackendConfig().epsilon_rule, max_iterations=50)

    def ate(mask) -> float:
        h = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.ids[g.edge_i[mask]],
                                  g.ids[g.edge_j[mask]], g.measurement_rotations[mask],
                                  g.measurement_translations[mask], g.information[mask], g.edge_kinds[mask])
        r = Optimizer(options).optimize(h)
        return absolute_trajectory_error(r.rotations, r.translations, sim.gt_R, sim.gt_t).position_rmse_m

    return ate(keep) / ate(np.ones(g.num_edges, dtype=bool))


def write_bag(messages: list[Message], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with BagWriter(path) as bag:
        for topic in (ODOM, LOOP, TRUTH):
            bag.register_topic(topic, TYPES[topic])
        for m in messages:
            bag.write(m.topic, m.msg, m.stamp_ns)
    return path


# ------------------------------------------------------------------------------------------ running
def run_scenario(name: str, out: Path, timeout: float = 600.0, extra: tuple[str, ...] = ()) -> dict:
    """Play scenario ``name`` through a fresh node; the replay summary plus ``alive`` and ``wall_s``."""
    scenario = SCENARIOS[name]
    bag = write_bag(scenario.build(drive(scenario.wrong_fraction, name=scenario.drive)), out / f"{name}.mcap")
    command = [sys.executable, "-m", "pgo_chordal.cli", "replay", str(bag), "--json", "--timeout", "120",
               "--node-log", str(out / f"{name}.node.log"), *scenario.replay_args, *extra]
    start = time.monotonic()
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    row = {"scenario": name, "sent": scenario.sent, "reference": scenario.reference, "alive": done.returncode == 0,
           "wall_s": time.monotonic() - start}
    if done.returncode == 0:
        row.update(json.loads(done.stdout))
    else:
        row["error"] = (done.stderr.strip().splitlines() or ["no output"])[-1]
    (out / f"{name}.json").write_text(json.dumps(row, indent=1, default=str))
    return row


def markdown(rows: list[dict]) -> str:
    ates = {r["scenario"]: r.get("ate_position_m_optimized") for r in rows}
    lines = ["| scenario | what the front-end sent | node alive | odometry rejected by reason | loop closures "
             "accepted / received | rejected by reason | optimisations (fatal) | ATE optimised (odometry) | "
             "ATE / reference |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ate = r.get("ate_position_m_optimized")
        reference_name = r.get("reference", "clean")
        reference = ates.get(reference_name)
        ratio = f"{ate / reference:.2f} ({reference_name})" if ate is not None and reference else "-"
        reasons = ", ".join(f"{k} {v}" for k, v in (r.get("loop_closures_rejected_by_reason") or {}).items() if v)
        odometry = ", ".join(f"{k} {v}" for k, v in (r.get("odometry_rejected_by_reason") or {}).items() if v)
        lines.append(
            f"| {r['scenario']} | {r['sent']} | {'yes' if r['alive'] else 'no: ' + r.get('error', '')} | "
            f"{odometry or '-'} | "
            f"{r.get('loop_closures_accepted', '-')} / {r.get('loop_closures_received', '-')} | {reasons or '-'} | "
            f"{r.get('optimizations', '-')} ({r.get('optimizations_fatal', '-')}) | "
            + (f"{ate:.3f} m ({r.get('ate_position_m_odometry', float('nan')):.3f} m)" if ate is not None else "-")
            + f" | {ratio} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/fault_injection"))
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--markdown", type=Path, help="rewrite the table between the markers of this file")
    parser.add_argument("--from-json", type=Path, metavar="DIR",
                        help="table the rows a previous run wrote into DIR (its --out, or the test's)")
    args = parser.parse_args(argv)
    names = [n for n in args.scenarios.split(",") if n]
    unknown = sorted(set(names) - set(SCENARIOS))
    if unknown:
        parser.error(f"unknown scenarios: {', '.join(unknown)} (known: {', '.join(SCENARIOS)})")
    rows = []
    for k, name in enumerate(names, 1):
        if args.from_json:
            if (args.from_json / f"{name}.json").is_file():
                rows.append(json.loads((args.from_json / f"{name}.json").read_text()))
            continue
        print(f"[{k}/{len(names)}] {name}: {SCENARIOS[name].sent}", file=sys.stderr, flush=True)
        rows.append(run_scenario(name, args.out))
    table = markdown(rows)
    print(table)
    if args.markdown:
        replace_between(args.markdown, MARKER_BEGIN, MARKER_END, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
