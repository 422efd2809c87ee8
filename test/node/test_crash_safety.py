"""Crash safety: MCAP logs readable after SIGKILL, atomic checkpoints, resume == uninterrupted.

Real processes throughout: ``pgo_node`` over rclpy / Fast DDS (loopback, a private domain)
fed ``bags/garage_tiny.mcap`` by this process, killed with SIGKILL mid-replay; writers of
bags and checkpoints killed in child processes. Independent readers: ``rosbags`` for the
MCAP, numpy's ``np.load`` for the checkpoint, an uninterrupted run for the resumed result.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import private_ros_domain
from rosbags.highlevel import AnyReader

from msg_adapters.bag import read_bag
from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.cli.replay import NodeProcess, ReplayClient, header_stamp_ns, messages_after_checkpoint
from pgo_chordal.core.errors import PgoError
from pgo_chordal.io.checkpoint import read_checkpoint, write_checkpoint
from pgo_chordal.sim.simulator import TINY_CONFIG, simulate

REPO = Path(__file__).resolve().parents[2]
BAG = REPO / "bags" / "garage_tiny.mcap"
PARAMS = REPO / "config" / "pgo.yaml"
DOMAIN_ID = str(100 + (os.getpid() + 25) % 100)  # not test_node_integration's
TOPICS = {"/odom": "nav_msgs/msg/Odometry", "/loop_closure": "geometry_msgs/msg/PoseWithCovarianceStamped"}
FLUSH_INTERVAL_S = 1.0
CHECKPOINT_EVERY = 40


# ============================================================== writers killed in child processes
def _run_child(script: str, tmp_path: Path, kill_after_line: str) -> list[str]:
    """Run ``script`` in a child; SIGKILL it once it printed ``kill_after_line``; return its output lines."""
    child = subprocess.Popen([sys.executable, "-c", script], cwd=tmp_path, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = []
    try:
        for line in child.stdout:
            lines.append(line.strip())
            if line.strip() == kill_after_line:
                child.send_signal(signal.SIGKILL)
                break
    finally:
        child.kill()
        child.wait(30)
    assert child.returncode == -signal.SIGKILL, lines
    return lines


def test_a_killed_bag_writer_leaves_a_complete_mcap_up_to_its_last_flush(tmp_path):
    """Flushed with ``complete=True`` the file is a valid MCAP that ``rosbags`` (which needs the footer)
    and the strict reader open; what was written after the flush (still in memory) is lost."""
    script = """
from msg_adapters.bag import BagWriter
from std_msgs.msg import String, UInt64
bag = BagWriter("live.mcap")
n = 0
for batch in range(3):
    for k in range(200):
        bag.write("/count", UInt64(data=n), 1_000_000 + n)
        n += 1
    bag.write("/text", String(data=f"batch {batch}"), 1_000_000 + n)
    n += 1
    bag.flush(complete=True)
    print("flushed", n, flush=True)
for k in range(50):  # never flushed
    bag.write("/count", UInt64(data=n + k), 1_000_000 + n + k)
print("unflushed written", flush=True)
import time
time.sleep(60)
"""
    lines = _run_child(script, tmp_path, "unflushed written")
    flushed = int([line for line in lines if line.startswith("flushed")][-1].split()[1])
    with AnyReader([tmp_path / "live.mcap"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        values = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert topics == {"/count": "std_msgs/msg/UInt64", "/text": "std_msgs/msg/String"}
    assert len(values) == flushed == 603
    assert [v.data for v in values if hasattr(v, "data") and isinstance(v.data, int)] == [
        n for n in range(603) if n % 201 != 200]
    assert len(list(read_bag(tmp_path / "live.mcap"))) == flushed  # the strict reader too


def test_a_killed_checkpoint_writer_leaves_the_previous_checkpoint(tmp_path):
    """Checkpoints of growing size written in a loop; SIGKILL at some point: the file is always a
    complete checkpoint, and exactly one of those written (no mixture, no partial file left visible)."""
    script = """
import numpy as np, sys
from pgo_chordal.io.checkpoint import write_checkpoint
for k in range(10_000):
    write_checkpoint("state.npz", {"values": np.full(200_000 + 1000 * k, k, dtype=np.int64)}, {"k": k})
    print("wrote", k, flush=True)
"""
    lines = _run_child(script, tmp_path, "wrote 5")
    arrays, meta = read_checkpoint(tmp_path / "state.npz")
    k = meta["k"]
    assert k >= 5 and np.all(arrays["values"] == k) and arrays["values"].shape == (200_000 + 1000 * k,)
    assert f"wrote {k}" in lines
    assert {p.name for p in tmp_path.iterdir()} <= {"state.npz", ".state.npz.partial"}


def test_unreadable_checkpoints_are_refused_naming_the_file(tmp_path):
    good = tmp_path / "good.npz"
    write_checkpoint(good, {"x": np.arange(3)}, {"format": "nothing"})
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:-40])
    not_npz = tmp_path / "text.npz"
    not_npz.write_text("hello")
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.arange(3))
    for path in (tmp_path / "missing.npz", truncated, not_npz, plain):
        with pytest.raises(PgoError, match=path.name):
            read_checkpoint(path)
    arrays, meta = read_checkpoint(good)
    with pytest.raises(PgoError, match="not a pgo_chordal.backend"):
        PoseGraphBackend.from_checkpoint(arrays, meta)


# ============================================================== back-end resume, no ROS
def _feed(backend: PoseGraphBackend, events, optimise: bool = True) -> None:
    for event in events:
        if event[0] == "odom":
            assert backend.add_odometry(*event[1:]).accepted
        else:
            assert backend.add_loop_closure(*event[1:]).accepted
            if optimise and backend.optimization_due():
                backend.optimize_pending(force=False)


@pytest.fixture(scope="module")
def tiny_events():
    run = simulate(TINY_CONFIG, seed=3)
    lc = run.loop_closures
    timed = sorted([(int(s), 0, k) for k, s in enumerate(run.stamps_ns)]
                   + [(int(s), 1, k) for k, s in enumerate(lc.publish_stamp_ns)])
    covariance = run.odom_pose_covariance
    return [("odom", int(run.stamps_ns[k]), run.odom_R[k], run.odom_t[k], covariance[k]) if kind == 0 else
            ("loop", int(lc.stamp_i_ns[k]), int(lc.stamp_j_ns[k]), lc.R[k], lc.t[k], lc.covariance_standard[k])
            for _, kind, k in timed]


@pytest.mark.parametrize("source", ["config", "message"])
def test_a_backend_resumed_from_a_checkpoint_file_continues_like_the_uninterrupted_one(tiny_events, tmp_path,
                                                                                       source):
    cfg = BackendConfig(keyframe_distance_m=0.3, odometry_covariance_source=source)
    cut = int(0.6 * len(tiny_events))
    assert sum(e[0] == "loop" for e in tiny_events[:cut]) >= 2 and sum(e[0] == "loop" for e in tiny_events[cut:])
    whole = PoseGraphBackend(cfg)
    _feed(whole, tiny_events)
    first = PoseGraphBackend(cfg)
    _feed(first, tiny_events[:cut])
    write_checkpoint(tmp_path / "ckpt.npz", *first.checkpoint_state())
    resumed = PoseGraphBackend.from_checkpoint(*read_checkpoint(tmp_path / "ckpt.npz"), cfg)
    assert resumed.config_differences(read_checkpoint(tmp_path / "ckpt.npz")[1]) == []
    _feed(resumed, tiny_events[cut:])
    a, b = whole.graph_copy(), resumed.graph_copy()
    assert (a.num_vertices, a.num_edges) == (b.num_vertices, b.num_edges)
    for name in ("edge_i", "edge_j", "measurement_rotations", "measurement_translations", "information",
                 "edge_kinds", "fixed"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-9)
    np.testing.assert_allclose(b.translations, a.translations, atol=1e-9)
    sa, sb = whole.statistics(), resumed.statistics()
    for key in ("keyframes", "keyframes_pending", "loop_closures_accepted", "optimizations", "odometry_received",
                "loop_closure_stamps_compensated", "odometry_history_samples", "default_covariances_used"):
        assert sa[key] == sb[key], key
    assert [r["sequence"] for r in whole.optimization_history()] == [r["sequence"] for r in
                                                                      resumed.optimization_history()]
    assert sb["last_final_chi2"] == pytest.approx(sa["last_final_chi2"], rel=1e-9)


def test_a_job_running_at_checkpoint_time_is_run_again_after_resuming(tiny_events):
    cfg = BackendConfig(keyframe_distance_m=0.3)
    cut = next(k for k in range(len(tiny_events) // 2, len(tiny_events)) if tiny_events[k][0] == "loop") + 1
    whole = PoseGraphBackend(cfg)
    _feed(whole, tiny_events[:cut])
    first = PoseGraphBackend(cfg)
    _feed(first, tiny_events[:cut - 1])
    assert first.add_loop_closure(*tiny_events[cut - 1][1:]).accepted
    taken = []
    original = first._jobs.run  # a test's view into the jobs module: checkpoint while the run is going

    def checkpoint_while_running(job):
        assert first.statistics()["optimization_running"]
        taken.append(first.checkpoint_state())
        return original(job)

    first._jobs.run = checkpoint_while_running
    running = first.optimize_pending()
    arrays, meta = taken[0]
    assert meta["loop_closures_pending"] == running.record["loop_closures_coalesced"] == 1
    resumed = PoseGraphBackend.from_checkpoint(arrays, meta, cfg)
    assert resumed.optimization_due()
    record = resumed.optimize_pending(force=False).record
    assert record["sequence"] == running.record["sequence"]
    np.testing.assert_allclose(resumed.snapshot().translations, whole.snapshot().translations, atol=1e-9)


# ============================================================== pgo_node killed mid-replay, then resumed
@pytest.fixture(scope="module")
def ros_env():
    with private_ros_domain(DOMAIN_ID) as env:
        yield env


@pytest.fixture(scope="module")
def bag_messages():
    return sorted(read_bag(BAG, list(TOPICS)), key=lambda m: m.stamp_ns)


def _start(ros_env, tmp: Path, name: str, **overrides) -> NodeProcess:
    params = {"use_sim_time": "true", "diagnostics_period_s": "0.05", "summary_path": str(tmp / f"{name}.json"),
              "checkpoint_every_keyframes": str(CHECKPOINT_EVERY)}
    params.update({k: str(v) for k, v in overrides.items()})
    return NodeProcess(PARAMS, params, ros_env, output=open(tmp / f"{name}.log", "w"))  # the child writes it


def _settled_replay(ros_env, tmp: Path, name: str, messages, **overrides) -> dict:
    """Play ``messages`` settling after every loop closure, stop the node (SIGINT), return its summary."""
    node = _start(ros_env, tmp, name, **overrides)
    client = ReplayClient(TOPICS)
    try:
        client.wait_for_node(node, 60)
        client.wait_idle(node, 60)  # a resumed node first re-runs what its checkpoint left pending
        client.play(messages, None, node, settle_after="/loop_closure")
        client.wait_taken(node, 60)
        client.wait_idle(node, 60)
    finally:
        client.close()
        status = node.stop()
    assert status == 0, (tmp / f"{name}.log").read_text()[-3000:]
    return json.loads((tmp / f"{name}.json").read_text())


@pytest.fixture(scope="module")
def crash(ros_env, bag_messages, tmp_path_factory):
    """An uninterrupted reference run, a run SIGKILLed at 70 % of the bag, and a run resumed from its
    checkpoint and fed the rest of the bag."""
    tmp = tmp_path_factory.mktemp("crash")
    reference = _settled_replay(ros_env, tmp, "reference", bag_messages, checkpoint_path=tmp / "reference.npz")

    node = _start(ros_env, tmp, "killed", checkpoint_path=tmp / "killed.npz", log_backend="mcap",
                  mcap_path=tmp / "killed.mcap", mcap_flush_interval_s=FLUSH_INTERVAL_S)
    client = ReplayClient(TOPICS)
    progress = []  # (monotonic time, messages the node reported taken)
    cut = int(0.7 * len(bag_messages))
    try:
        client.wait_for_node(node, 60)
        # 10x real time: the cut comes about 4.5 s in, several flush intervals and checkpoints after the start
        client.play(bag_messages[:cut], 10.0, node, settle_after="/loop_closure",
                    on_published=lambda _: progress.append((time.monotonic(), client.taken)))
        node.process.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        node.process.wait(30)
    finally:
        client.close()
        node.process.kill()
    assert node.process.returncode == -signal.SIGKILL
    shutil.copyfile(tmp / "killed.npz", tmp / "resume.npz")
    meta = read_checkpoint(tmp / "resume.npz")[1]
    rest = messages_after_checkpoint(bag_messages, meta)
    resumed = _settled_replay(ros_env, tmp, "resumed", rest, resume_from=tmp / "resume.npz",
                              checkpoint_path=tmp / "resumed.npz")
    return {"tmp": tmp, "reference": reference, "resumed": resumed, "progress": progress, "killed_at": killed_at,
            "cut": cut, "checkpoint_meta": meta, "rest": rest}


def test_the_mcap_of_a_killed_node_holds_every_input_older_than_the_flush_interval(crash, bag_messages):
    """The file opens with ``rosbags`` (the flushes leave a complete MCAP behind); only a kill landing
    during a flush (a few ms per half-interval) leaves an unfinished file, which our ``recover=True``
    reader then reads up to the previous flush -- the guarantee is the same, the reader is reported."""
    path = crash["tmp"] / "killed.mcap"
    try:
        with AnyReader([path]) as reader:
            logged = [(c.topic, bytes(raw)) for c, _, raw in reader.messages() if c.topic in TOPICS]
        which = "rosbags"
    except Exception as exc:  # only acceptable when the file really is cut inside a chunk write
        which = f"recover=True after rosbags failed ({exc})"
        with pytest.warns(Warning, match="unfinished or damaged"):
            logged = [(m.topic, m.data) for m in read_bag(path, list(TOPICS), recover=True)]
    # taken by the node (so logged, the log is written before processing) more than one interval before the kill
    old_enough = [taken for at, taken in crash["progress"] if at <= crash["killed_at"] - FLUSH_INTERVAL_S - 0.05]
    must_have = max(old_enough)
    print(f"read with {which}: {len(logged)} inputs logged, {must_have} older than {FLUSH_INTERVAL_S} s, "
          f"{crash['cut']} sent before the kill")
    assert must_have > 200  # the test means something: seconds of replay before the kill
    assert must_have <= len(logged) <= crash["cut"]
    assert logged == [(m.topic, m.data) for m in bag_messages[:len(logged)]]  # byte for byte, in order


def test_the_checkpoint_of_the_killed_node_loads_and_is_recent(crash):
    meta = crash["checkpoint_meta"]
    backend = PoseGraphBackend.from_checkpoint(*read_checkpoint(crash["tmp"] / "resume.npz"))
    stats = backend.statistics()
    assert stats["keyframes"] == meta["keyframes_sealed"] >= 2 * CHECKPOINT_EVERY
    assert stats["edges"] == stats["keyframes"] - 1 + stats["loop_closure_edges"] and stats["loop_closure_edges"] >= 1
    # written at the 40-keyframe steps: at most two steps (one written, one maybe still queued) behind the kill
    inputs = meta["node"]["inputs"]["received"]
    assert 0 <= crash["cut"] - (inputs["odometry"] + inputs.get("loop_closure", 0)) < 500
    # the rest of the bag: odometry after the newest checkpointed one, the loop closures not received
    rest = crash["rest"]
    assert all(header_stamp_ns(m.data) > meta["last_odometry_stamp_ns"] for m in rest if m.topic == "/odom")
    assert sum(m.topic == "/loop_closure" for m in rest) == 9 - inputs.get("loop_closure", 0)
    assert sum(m.topic == "/odom" for m in rest) == 1294 - inputs["odometry"]


def test_the_resumed_node_ends_where_the_uninterrupted_one_does(crash):
    """Why this equality holds by construction: every run is played settling after each loop closure
    (the next message is sent once the node is idle), so each optimisation runs on exactly the bag's
    messages before its loop closure and no message arrives during a run; keyframe selection and
    stamp matching are functions of the messages. The checkpoint, snapshotted right after an input
    (in the executor, between two messages) holds the whole back-end state at that message, and the
    resumed node is fed exactly the messages after it. The resumed node then performs the same
    computations from the same state, so the final chi2 agrees to rounding (1e-6 relative allowed)."""
    reference, resumed = crash["reference"], crash["resumed"]
    for key in ("keyframes", "edges", "loop_closures_accepted", "loop_closures_received", "odometry_received",
                "optimizations", "optimizations_fatal"):
        assert resumed[key] == reference[key], key
    assert reference["loop_closures_received"] == 9 and reference["optimizations"] >= 5
    assert resumed["final_chi2"] == pytest.approx(reference["final_chi2"], rel=1e-6)
    a, b = np.array(reference["trajectory"]["optimized"]), np.array(resumed["trajectory"]["optimized"])
    np.testing.assert_allclose(b, a, atol=1e-6)
    print(f"final chi2 uninterrupted {reference['final_chi2']!r}, resumed {resumed['final_chi2']!r}")


def test_the_shutdown_checkpoint_is_the_final_state(crash):
    backend = PoseGraphBackend.from_checkpoint(*read_checkpoint(crash["tmp"] / "reference.npz"))
    reference = crash["reference"]
    stats = backend.statistics()
    assert stats["keyframes"] == reference["keyframes"] and stats["optimizations"] == reference["optimizations"]
    t = backend.snapshot().translations
    np.testing.assert_allclose(t, np.array(reference["trajectory"]["optimized"])[:, :3], atol=1e-9)
    # one due at every 40 keyframes: written, or replaced by a newer snapshot before the worker could write it
    assert reference["checkpoints_written"] >= 1
    assert (reference["checkpoints_written"] + reference["checkpoints_superseded"]
            >= reference["keyframes"] // CHECKPOINT_EVERY)
