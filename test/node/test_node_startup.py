"""``pgo_node``'s start-up checks: every parameter validated before anything starts (real processes).

A parameter that cannot work ends the process within seconds with exit status 2 and one line
``pgo_node: invalid parameter NAME: reason`` on stderr, no traceback, and nothing left behind: the
issue's cases (``max_iterations:=0`` formerly started and then reported every correct closure
inconsistent; ``keyframe_distance_m:=.nan`` disabled the threshold; ``rerun_target:=/proc/x.rrd`` ended
in a traceback; a ``checkpoint_path`` in a place nobody can write was accepted and failed at the first
checkpoint) and their relatives. A misspelt override is warned about by name, and the node runs.

The tests run as root too, which may write anywhere but not into ``/proc`` or below a regular file:
those are the "non-writable places".
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import test_node_integration as integration
from test_node_integration import start_node, wait_for_log

REPO = Path(__file__).resolve().parents[2]
PARAMS = REPO / "config" / "pgo.yaml"
ros_env = integration.ros_env  # the fixture: private ROS_DOMAIN_ID, localhost discovery
START_LIMIT_S = 20.0  # "within seconds": imports and rclpy's start take ~2 s here


def run_node(ros_env, *overrides: str, timeout_s: float = 60.0) -> tuple[subprocess.CompletedProcess, float]:
    command = [sys.executable, "-m", "pgo_chordal.node.pgo_node", "--ros-args", "--params-file", str(PARAMS)]
    for override in overrides:
        command += ["-p", override]
    start = time.monotonic()
    done = subprocess.run(command, env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)
    return done, time.monotonic() - start


def cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """case -> (overrides, the parameter the one line must name)."""
    regular_file = tmp / "a_file"
    regular_file.write_text("not a directory\n")
    return {
        # the issue's
        "max_iterations 0": (["max_iterations:=0"], "max_iterations"),
        "keyframe_distance_m nan": (["keyframe_distance_m:=.nan"], "keyframe_distance_m"),
        "rerun_target in /proc": (["log_backend:=rerun", "rerun_target:=/proc/x.rrd"], "rerun_target"),
        "checkpoint_path not writable": (["checkpoint_path:=/proc/pgo_chordal/checkpoint.npz"], "checkpoint_path"),
        # and their relatives
        "checkpoint_path below a file": ([f"checkpoint_path:={regular_file}/checkpoint.npz"], "checkpoint_path"),
        "summary_path not writable": (["summary_path:=/proc/summary.json"], "summary_path"),
        "output_directory is a file": ([f"output_directory:={regular_file}"], "output_directory"),
        "mcap_path not writable": (["log_backend:=mcap", "mcap_path:=/proc/run.mcap"], "mcap_path"),
        "mcap bag directory below a file": (["log_backend:=both", f"mcap_path:={regular_file}/bag",
                                             f"rerun_target:={tmp}/ok.rrd"], "mcap_path"),
        "rerun_target URL without a port number": (["log_backend:=rerun",
                                                    "rerun_target:=rerun+http://127.0.0.1:port/proxy"],
                                                   "rerun_target"),
        "rerun_target neither file nor URL": (["log_backend:=rerun", "rerun_target:=recording.txt"], "rerun_target"),
        "resume_from missing": ([f"resume_from:={tmp}/no_such_checkpoint.npz"], "resume_from"),
        "period infinite": (["diagnostics_period_s:=.inf"], "diagnostics_period_s"),
        "integer given a fraction": (["checkpoint_every_keyframes:=2.5"], "checkpoint_every_keyframes"),
        "string for a number": (["epsilon:=abc"], "epsilon"),
        "empty frame": (["map_frame:=''"], "map_frame"),
    }


CASES = list(cases(Path("/tmp")))  # the names only (the paths are made per test)


@pytest.mark.parametrize("case", CASES)
def test_an_invalid_parameter_ends_the_start_with_one_line_and_status_2(ros_env, tmp_path, case):
    overrides, name = cases(tmp_path)[case]
    before = sorted(tmp_path.rglob("*"))
    done, seconds = run_node(ros_env, *overrides)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr[-2000:]
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"pgo_node: invalid parameter {name}: "), lines[0]
    assert len(lines[0]) > len(f"pgo_node: invalid parameter {name}: ") + 5  # and says why
    assert "Traceback" not in done.stderr + done.stdout
    assert seconds < START_LIMIT_S
    assert sorted(tmp_path.rglob("*")) == before  # the checks leave nothing behind (probe files, directories)


def test_the_checks_create_nothing_for_paths_that_are_fine(ros_env, tmp_path):
    """Writable paths that do not exist yet pass the checks without being created; a later invalid parameter
    still ends the start, leaving the tree as it was."""
    done, _ = run_node(ros_env, f"output_directory:={tmp_path}/new/out", f"summary_path:={tmp_path}/s/summary.json",
                       f"checkpoint_path:={tmp_path}/c/checkpoint.npz", "log_backend:=mcap",
                       f"mcap_path:={tmp_path}/m/run.mcap", f"resume_from:={tmp_path}/missing.npz")
    assert done.returncode == 2 and "invalid parameter resume_from" in done.stderr, done.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_misspelt_parameter_is_warned_about_by_name_and_the_node_runs(ros_env, tmp_path):
    node, log = start_node(ros_env, tmp_path, keyframe_distanse_m="0.5", no_such_setting="3")
    try:
        text = wait_for_log(log, "listening on", timeout_s=60.0)
        assert "listening on" in text, text
        assert "parameter keyframe_distanse_m is not a parameter of pgo_chordal" in text
        assert "did you mean keyframe_distance_m?" in text
        assert "parameter no_such_setting is not a parameter of pgo_chordal" in text
        node.check_alive()
    finally:
        status = node.stop()
    assert status == 0, log.read_text()[-2000:]
