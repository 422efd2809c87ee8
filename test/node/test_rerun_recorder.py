"""RerunRecorder writes what it documents (checked by reading the .rrd back) and the PNG helpers.

The recording is read back two independent ways: the ``rerun`` CLI shipped with the SDK
(``rrd verify`` / ``rrd print``) and the SDK's chunk reader (``rr.chunk.RrdReader``), which
gives the logged values, their timelines and the blueprint.
"""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, EDGE_KIND_OTHER
from pgo_chordal.core.se3 import exp_so3
from pgo_chordal.node.rerun_recorder import ENTITY, RecorderTarget, RerunRecorder, loop_closure_mask, parse_target

RERUN_CLI = Path(sys.executable).with_name("rerun")
T0 = 1_700_000_000_000_000_000
N = 6


def circle_poses(n: int, radius: float = 5.0, wobble: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    angle = np.linspace(0.0, 1.5 * np.pi, n)
    t = np.stack([radius * np.cos(angle), radius * np.sin(angle), 0.1 * np.arange(n) + wobble], axis=1)
    R = exp_so3(np.stack([0.1 * np.ones(n), -0.05 * np.ones(n), angle], axis=1))
    return R, t


# Consecutive odometry, one tagged loop closure (0-4), one untagged long edge (1-5) that
# must be drawn as a loop closure, one untagged consecutive edge (2-3) drawn as odometry.
EDGE_I = np.array([0, 1, 2, 3, 4, 0, 1, 2])
EDGE_J = np.array([1, 2, 3, 4, 5, 4, 5, 3])
EDGE_KINDS = np.array([EDGE_KIND_ODOMETRY] * 5 + [EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_OTHER, EDGE_KIND_OTHER])
LOOP = np.array([False] * 5 + [True, True, False])

OPTIMIZATIONS = [
    # (stamp, index, stats)
    (T0 + 10_000_000_000, 1, {"chi2_before": 1234.5, "chi2_after": 12.5, "iterations": 7,
                              "optimization_ms": 3.25, "latency_ms": 9.5, "status": "converged"}),
    (T0 + 20_000_000_000, 2, {"chi2_before": 250.0, "chi2_after": 0.5, "iterations": 4,
                              "optimization_ms": 2.0, "linear_solver_ms": 1.5}),
]
KEYFRAME_STAMPS = [T0 + k * 1_000_000_000 for k in range(1, 4)] + [T0 + 15_000_000_000]


def chunks_by_entity(path: Path, store=None) -> dict[str, list]:
    with warnings.catch_warnings():
        # A proxy's --save file has no footer; the whole-file scan used instead is fine here.
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = rr.chunk.RrdReader(path)
        chunks = list(reader.stream(store=store))
    by_entity = defaultdict(list)
    for chunk in chunks:
        by_entity[chunk.entity_path.lstrip("/")].append(chunk)
    return by_entity


def temporal_rows(chunks: list, column: str) -> list[tuple[int, int, object]]:
    """``(ros_time ns, optimization, value)`` of every temporal row, in ``ros_time`` order."""
    rows = []
    for chunk in chunks:
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        stamps = batch.column("ros_time").cast(pa.int64()).to_pylist()
        rows += zip(stamps, batch.column("optimization").to_pylist(), batch.column(column).to_pylist())
    return sorted(rows, key=lambda row: row[0])


def static_rows(chunks: list, column: str) -> list:
    return [value for chunk in chunks if chunk.is_static
            for value in chunk.to_record_batch().column(column).to_pylist()]


def write_session(recorder: RerunRecorder) -> dict:
    """Three keyframe updates, optimisation 1, one more keyframe update, optimisation 2."""
    R_gt, t_gt = circle_poses(N)
    recorder.log_ground_truth(R_gt, t_gt)
    logged = {"keyframes": [], "after": []}
    for k, stamp in enumerate(KEYFRAME_STAMPS[:3]):
        R, t = circle_poses(N, wobble=0.3 * (k + 1))
        recorder.log_keyframes(stamp, R, t)
        logged["keyframes"].append((R, t))
    for n, (stamp, index, stats) in enumerate(OPTIMIZATIONS):
        if n == 1:
            R, t = circle_poses(N, wobble=0.7)
            recorder.log_keyframes(KEYFRAME_STAMPS[3], R, t)
            logged["keyframes"].append((R, t))
        before = circle_poses(N, wobble=0.5 + n)
        after = circle_poses(N, wobble=0.01 * (n + 1))
        recorder.log_optimization(stamp, index, before, after, EDGE_I, EDGE_J, EDGE_KINDS, stats)
        logged["after"].append(after)
    recorder.log_scalar("keyframes/count", T0 + 21_000_000_000, 6)
    return logged


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rerun") / "session.rrd"
    with RerunRecorder(path, recording_name="unit test session", keyframe_axis_length=0.5) as recorder:
        logged = write_session(recorder)
    return path, logged


# -- targets ------------------------------------------------------------------------------


def test_targets_are_classified_and_shorthands_translated():
    assert parse_target("out/run.rrd") == RecorderTarget("file", "out/run.rrd")
    assert parse_target(Path("/tmp/X.RRD")) == RecorderTarget("file", "/tmp/X.RRD")
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert parse_target(url) == RecorderTarget("grpc", url)
    assert parse_target("rerun+https://viewer.example:443/proxy").kind == "grpc"
    assert parse_target("grpc://10.0.0.2:9877") == RecorderTarget("grpc", "rerun+http://10.0.0.2:9877/proxy")
    assert parse_target("tcp://localhost:9876") == RecorderTarget("grpc", "rerun+http://localhost:9876/proxy")


@pytest.mark.parametrize("bad", ["run.mcap", "http://127.0.0.1:9876/proxy", "tcp://host", "file.rrd.txt", ""])
def test_unsupported_targets_are_rejected(bad):
    with pytest.raises(ValueError, match="unsupported Rerun target"):
        parse_target(bad)


def test_malformed_viewer_url_is_a_value_error():
    with pytest.raises(ValueError, match="invalid Rerun viewer address"):
        RerunRecorder("rerun+http://127.0.0.1:9876")  # the SDK requires the /proxy path


def test_loop_closure_mask_uses_tags_then_index_adjacency():
    np.testing.assert_array_equal(loop_closure_mask(EDGE_I, EDGE_J, EDGE_KINDS), LOOP)
    # A tagged odometry edge stays odometry even between non-consecutive vertices.
    assert not loop_closure_mask([0], [7], [EDGE_KIND_ODOMETRY])[0]
    with pytest.raises(ValueError, match="differ in length"):
        loop_closure_mask([0, 1], [1, 2], [EDGE_KIND_ODOMETRY])


# -- the recording file ---------------------------------------------------------------------


def test_cli_verifies_the_file(recording):
    path, _ = recording
    done = subprocess.run([RERUN_CLI, "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "1 file verified without error" in done.stderr + done.stdout


def test_cli_print_lists_every_documented_entity(recording):
    path, _ = recording
    done = subprocess.run([RERUN_CLI, "rrd", "print", path], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    printed = {line.split(" - ")[1].lstrip("/") for line in done.stdout.splitlines()
               if line.startswith("Chunk(") and " - " in line}
    expected = {value for key, value in ENTITY.items() if key != "metrics"} | {"plots/metrics/keyframes/count"}
    assert expected <= printed, expected - printed


def test_one_recording_with_its_name_and_a_blueprint(recording):
    path, _ = recording
    reader = rr.chunk.RrdReader(path)
    recordings, blueprints = reader.recordings(), reader.blueprints()
    assert [r.application_id for r in recordings] == ["pgo_chordal"]
    assert len(blueprints) == 1 and blueprints[0].application_id == "pgo_chordal"
    properties = [c for c in chunks_by_entity(path)["__properties"]
                  if "RecordingInfo:name" in c.to_record_batch().schema.names]
    assert static_rows(properties, "RecordingInfo:name") == [["unit test session"]]


def test_blueprint_puts_the_graph_beside_chi2_and_timing_plots(recording):
    path, _ = recording
    store = rr.chunk.RrdReader(path).blueprints()[0]
    views = {}
    for chunks in chunks_by_entity(path, store).values():
        for chunk in chunks:
            batch = chunk.to_record_batch()
            if "ViewBlueprint:space_origin" in batch.schema.names:
                origin = batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]
                views[origin] = batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
    assert views == {"world": "3D", "plots/chi2": "TimeSeries", "plots/time_ms": "TimeSeries",
                     "plots/iterations": "TimeSeries", "plots/metrics": "TimeSeries"}


def test_scalars_have_one_row_per_optimisation_on_both_timelines(recording):
    path, _ = recording
    by_entity = chunks_by_entity(path)

    def series(entity):
        return [(stamp, index, values[0]) for stamp, index, values in
                temporal_rows(by_entity[entity], "Scalars:scalars")]

    stamps_indices = [(stamp, index) for stamp, index, _ in OPTIMIZATIONS]
    for key in ("chi2_before", "chi2_after"):
        expected = [(s, i, math.log10(stats[key])) for s, i, stats in OPTIMIZATIONS]
        got = series(ENTITY[key])
        assert [(s, i) for s, i, _ in got] == stamps_indices
        np.testing.assert_allclose([v for *_, v in got], [v for *_, v in expected], rtol=1e-12)
    assert series(ENTITY["iterations"]) == [(s, i, float(st["iterations"])) for s, i, st in OPTIMIZATIONS]
    assert series(ENTITY["optimization_ms"]) == [(s, i, st["optimization_ms"]) for s, i, st in OPTIMIZATIONS]
    # latency only where the stats had it; unknown numeric stats go to plots/metrics, strings nowhere.
    assert series(ENTITY["latency_ms"]) == [(OPTIMIZATIONS[0][0], 1, 9.5)]
    assert series("plots/metrics/linear_solver_ms") == [(OPTIMIZATIONS[1][0], 2, 1.5)]
    assert series("plots/metrics/keyframes/count") == [(T0 + 21_000_000_000, 2, 6.0)]
    assert not any("status" in entity for entity in by_entity)


def test_series_styles_are_static_and_distinct(recording):
    path, _ = recording
    by_entity = chunks_by_entity(path)
    names = [static_rows(by_entity[ENTITY[k]], "SeriesLines:names")[0][0] for k in ("chi2_before", "chi2_after")]
    assert names == ["log10 chi2 before", "log10 chi2 after"]
    colors = {static_rows(by_entity[ENTITY[k]], "SeriesLines:colors")[0][0] for k in ("chi2_before", "chi2_after")}
    assert len(colors) == 2


def test_optimised_trajectory_follows_keyframe_updates_and_optimisations(recording):
    path, logged = recording
    rows = temporal_rows(chunks_by_entity(path)[ENTITY["optimized"]], "LineStrips3D:strips")
    expected_t = [t for _, t in logged["keyframes"][:3]] + [logged["after"][0][1], logged["keyframes"][3][1],
                                                            logged["after"][1][1]]
    expected_stamps = KEYFRAME_STAMPS[:3] + [OPTIMIZATIONS[0][0], KEYFRAME_STAMPS[3], OPTIMIZATIONS[1][0]]
    assert [stamp for stamp, _, _ in rows] == expected_stamps
    # Keyframe updates carry the index of the last optimisation (0 before the first).
    assert [index for _, index, _ in rows] == [0, 0, 0, 1, 1, 2]
    for (_, _, strips), t in zip(rows, expected_t, strict=True):
        assert len(strips) == 1
        np.testing.assert_allclose(np.array(strips[0]), t, rtol=0, atol=1e-6)  # stored as float32


def test_before_trajectory_and_edges_are_drawn_per_optimisation(recording):
    path, logged = recording
    by_entity = chunks_by_entity(path)
    before = temporal_rows(by_entity[ENTITY["before"]], "LineStrips3D:strips")
    assert [(s, i) for s, i, _ in before] == [(s, i) for s, i, _ in OPTIMIZATIONS]
    np.testing.assert_allclose(np.array(before[1][2][0]), circle_poses(N, wobble=1.5)[1], atol=1e-6)

    for key, mask in (("loop_closure_edges", LOOP), ("odometry_edges", ~LOOP)):
        rows = temporal_rows(by_entity[ENTITY[key]], "LineStrips3D:strips")
        assert len(rows) == len(OPTIMIZATIONS)
        for (_, _, segments), (_, t_after) in zip(rows, logged["after"], strict=True):
            expected = np.stack([t_after[EDGE_I[mask]], t_after[EDGE_J[mask]]], axis=1)
            np.testing.assert_allclose(np.array(segments), expected, atol=1e-6)
    # Colours are stored packed as 0xRRGGBBAA, one for the whole batch.
    loop_color = set(temporal_rows(by_entity[ENTITY["loop_closure_edges"]], "LineStrips3D:colors")[0][2])
    odom_color = set(temporal_rows(by_entity[ENTITY["odometry_edges"]], "LineStrips3D:colors")[0][2])
    assert len(loop_color) == len(odom_color) == 1 and loop_color != odom_color


def test_keyframe_points_and_axes_match_poses(recording):
    path, logged = recording
    by_entity = chunks_by_entity(path)
    R, t = logged["after"][1]
    points = temporal_rows(by_entity[ENTITY["keyframes"]], "Points3D:positions")[-1][2]
    np.testing.assert_allclose(np.array(points), t, atol=1e-6)
    rows = by_entity[ENTITY["keyframe_axes"]]
    origins = np.array(temporal_rows(rows, "Arrows3D:origins")[-1][2])
    vectors = np.array(temporal_rows(rows, "Arrows3D:vectors")[-1][2])
    assert origins.shape == vectors.shape == (3 * N, 3)
    np.testing.assert_allclose(origins.reshape(N, 3, 3), np.repeat(t[:, None, :], 3, axis=1), atol=1e-6)
    # Arrow k of keyframe n is the body axis k (column k of R) at the configured length 0.5.
    np.testing.assert_allclose(vectors.reshape(N, 3, 3), 0.5 * np.swapaxes(R, 1, 2), atol=1e-6)


def test_ground_truth_is_static(recording):
    path, _ = recording
    chunks = chunks_by_entity(path)[ENTITY["ground_truth"]]
    assert all(chunk.is_static for chunk in chunks)
    np.testing.assert_allclose(np.array(static_rows(chunks, "LineStrips3D:strips")[0][0]), circle_poses(N)[1],
                               atol=1e-6)


# -- live viewer ---------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_port(port: int, process: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert process.poll() is None, process.stderr.read()
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"rerun proxy did not listen on {port}")


def stop_proxy(proxy: subprocess.Popen, log_path) -> None:
    """Ctrl-C the rerun proxy (it finishes ``--save`` and exits); SIGTERM if it lingers.

    Its shutdown took more than 20 s twice, in the full suite in a fresh venv (2 of 4 runs;
    never when run alone, 30 tries, loaded or not; not a client left connected: it exits with
    one). What the test checks is the file it saved, so a slow exit is not the failure;
    a proxy that ignores SIGTERM too is, with its log attached.
    """
    for sig, timeout in ((signal.SIGINT, 30), (signal.SIGTERM, 10)):
        proxy.send_signal(sig)
        try:
            proxy.wait(timeout=timeout)
            return
        except subprocess.TimeoutExpired:
            continue
    proxy.kill()
    proxy.wait()
    log_tail = Path(log_path).read_text()[-2000:]
    raise AssertionError(f"rerun proxy did not exit on SIGINT or SIGTERM; its log:\n{log_tail}")


def test_streams_to_a_live_grpc_proxy(tmp_path):
    port = free_port()
    saved = tmp_path / "received.rrd"
    # A headless stand-in for the viewer: the CLI's gRPC proxy, saving what it receives.
    # the proxy's log goes to a file: an unread pipe could fill and block it
    proxy_log = (tmp_path / "proxy.log").open("w")
    proxy = subprocess.Popen([RERUN_CLI, "--serve-grpc", "--port", str(port), "--save", saved],
                             stdout=subprocess.DEVNULL, stderr=proxy_log, text=True)
    try:
        wait_for_port(port, proxy)
        with RerunRecorder(f"grpc://127.0.0.1:{port}") as recorder:
            assert recorder.target.location == f"rerun+http://127.0.0.1:{port}/proxy"
            write_session(recorder)
            recorder.flush()
    finally:
        stop_proxy(proxy, tmp_path / "proxy.log")
        proxy_log.close()
    by_entity = chunks_by_entity(saved)
    chi2_after = temporal_rows(by_entity[ENTITY["chi2_after"]], "Scalars:scalars")
    np.testing.assert_allclose([v[0] for *_, v in chi2_after], [math.log10(12.5), math.log10(0.5)], rtol=1e-12)
    assert ENTITY["loop_closure_edges"] in by_entity and ENTITY["ground_truth"] in by_entity


def test_flush_to_an_unreachable_viewer_raises_connection_error():
    recorder = RerunRecorder(f"grpc://127.0.0.1:{free_port()}", flush_timeout_s=0.5)
    recorder.log_scalar("x", T0, 1.0)
    with pytest.raises(ConnectionError, match="did not accept"):
        recorder.flush()
    with pytest.raises(ConnectionError, match="did not accept"):
        recorder.close()
    recorder.close()  # already closed: nothing left to flush, no second error


# -- input validation and lifecycle ---------------------------------------------------------------


def test_bad_inputs_are_rejected_before_logging(tmp_path):
    R, t = circle_poses(N)
    with RerunRecorder(tmp_path / "bad.rrd") as recorder:
        with pytest.raises(ValueError, match="expected R"):
            recorder.log_keyframes(T0, R, t[:-1])
        t_nan = t.copy()
        t_nan[2, 1] = np.nan
        with pytest.raises(ValueError, match="non-finite"):
            recorder.log_keyframes(T0, R, t_nan)
        with pytest.raises(ValueError, match="stamp_ns"):
            recorder.log_keyframes(-1, R, t)
        with pytest.raises(ValueError, match="out of range"):
            recorder.log_optimization(T0, 1, (R, t), (R, t), [0], [N], [EDGE_KIND_ODOMETRY], {})
        with pytest.raises(ValueError, match="before has"):
            recorder.log_optimization(T0, 1, (R[:2], t[:2]), (R, t), [0], [1], [EDGE_KIND_ODOMETRY], {})
        with pytest.raises(ValueError, match="real number"):
            recorder.log_scalar("x", T0, "1.0")
        with pytest.raises(ValueError, match="empty"):
            recorder.log_scalar("//", T0, 1.0)
    assert set(chunks_by_entity(tmp_path / "bad.rrd")) <= {"__properties", *ENTITY.values()}


def test_close_is_idempotent_and_logging_after_close_fails(tmp_path):
    recorder = RerunRecorder(tmp_path / "closed.rrd")
    recorder.close()
    recorder.close()
    R, t = circle_poses(N)
    with pytest.raises(RuntimeError, match="closed"):
        recorder.log_keyframes(T0, R, t)
    with pytest.raises(RuntimeError, match="closed"):
        recorder.flush()


# -- PNG helpers ------------------------------------------------------------------------------------
