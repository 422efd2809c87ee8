"""``pgo-chordal replay``'s ways to play a bag: ``--rate R|max`` (no flow control, like ``ros2 bag play``) next to
the flow-controlled ``--fast`` and ``--paced R``; and the summary's input accounting (real processes, real DDS).

* ``--rate max`` sends the whole bag before the node has taken a fraction of it (no window, no waits at topic
  switches), then waits for the node: every message taken or counted lost, none unaccounted, and the summary
  carries every counter of the node's statistics (``odometry_lost``, the back-end's held / duplicate / ... as
  they exist);
* ``--rate 10`` sends on the bag's schedule at ten times real time, whatever the node does;
* ``--paced 20`` keeps the flow control (at most ``--window`` messages ahead of the node);
* the options parse as documented (no DDS).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import test_node_integration as integration

from pgo_chordal.cli.replay import Playback, add_arguments, playback

REPO = Path(__file__).resolve().parents[2]
TINY_BAG = REPO / "bags" / "garage_tiny.mcap"  # 1294 odometry messages, 9 loop closures, 64.6 s
TINY_MESSAGES, TINY_SECONDS = 1303, 64.65
ros_env = integration.ros_env  # the fixture: private ROS_DOMAIN_ID, localhost discovery


def replay(ros_env, tmp_path: Path, *options: str, timeout_s: float = 240.0) -> tuple[dict, str]:
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(TINY_BAG), "--json",
                           "--node-log", str(tmp_path / "node.log"), *options],
                          env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout), done.stderr


def assert_accounted(result: dict) -> None:
    assert result["messages_published"] == TINY_MESSAGES
    assert result["input_messages_taken"] + result["messages_lost"] == TINY_MESSAGES
    assert result["messages_unaccounted"] == 0
    assert result["odometry_received"] + result["loop_closures_received"] == result["input_messages_taken"]
    # the node's own counters, all of them, under their own keys
    for key in ("odometry_lost", "loop_closures_lost", "odometry_rejected_by_reason",
                "loop_closures_rejected_by_reason", "loop_closures_pending", "keyframes", "optimizations"):
        assert key in result, key
    assert result["optimizations_fatal"] == 0


def test_rate_max_sends_without_flow_control_and_accounts_for_every_message(ros_env, tmp_path):
    result, _ = replay(ros_env, tmp_path, "--rate", "max")
    print({k: result[k] for k in ("send_wall_seconds", "play_wall_seconds", "taken_at_end_of_play",
                                  "input_messages_taken", "messages_lost", "loop_closures_accepted")})
    assert result["mode"] == "rate max" and result["flow_control"] is False
    # no flow control: the bag is out long before the node has taken it (the node needs about 1 ms a message)
    assert result["taken_at_end_of_play"] < 0.5 * TINY_MESSAGES
    assert result["send_wall_seconds"] < 0.5 * result["play_wall_seconds"]
    assert_accounted(result)
    assert result["messages_lost"] == 0  # keep-all at both ends: nothing is dropped on the way
    assert result["odometry_lost"] == 0 and result["loop_closures_lost"] == 0


def test_rate_10_sends_on_the_bags_schedule(ros_env, tmp_path):
    result, _ = replay(ros_env, tmp_path, "--rate", "10")
    assert result["mode"] == "rate 10" and result["flow_control"] is False
    assert TINY_SECONDS / 10 - 0.5 < result["send_wall_seconds"] < TINY_SECONDS / 10 + 3.0
    assert_accounted(result)


def test_paced_keeps_the_flow_control(ros_env, tmp_path):
    result, err = replay(ros_env, tmp_path, "--paced", "20", "--window", "50")
    assert result["mode"] == "paced 20" and result["flow_control"] is True
    assert result["taken_at_end_of_play"] >= TINY_MESSAGES - 50  # never more than the window ahead
    assert result["send_wall_seconds"] > TINY_SECONDS / 20 - 0.5
    assert_accounted(result)
    assert result["loop_closures_accepted"] == result["loop_closures_received"] == 9  # the bag's order kept
    assert "[replay]" in err


def test_the_table_says_what_was_taken_lost_and_rejected(ros_env, tmp_path):
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(TINY_BAG), "--rate", "max",
                           "--node-log", str(tmp_path / "node.log")],
                          env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = {line.split("  ", 1)[0]: line for line in done.stdout.splitlines()}
    assert f"{TINY_MESSAGES} of {TINY_MESSAGES} published, 0 lost" in rows["inputs taken"]
    assert "rate max" in rows["bag"]
    assert "lost 0" in rows["odometry messages"] and "lost 0" in rows["loop closures"]


# ============================================================== options (no DDS)
def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_arguments(parser)
    return parser.parse_args(["bag.mcap", *argv])


@pytest.mark.parametrize("argv, expected", [
    ((), Playback(1.0, flow_control=True)),
    (("--fast",), Playback(None, flow_control=True)),
    (("--paced", "3"), Playback(3.0, flow_control=True)),
    (("--rate", "2.5"), Playback(2.5, flow_control=False)),
    (("--rate", "max"), Playback(None, flow_control=False)),
    (("--rate", "MAX"), Playback(None, flow_control=False)),
])
def test_playback_options(argv, expected):
    assert playback(parse(*argv)) == expected


@pytest.mark.parametrize("argv", [("--rate", "0"), ("--rate", "-1"), ("--rate", "nan"), ("--rate", "fast"),
                                  ("--paced", "max"), ("--rate", "2", "--fast"), ("--paced", "2", "--rate", "2")])
def test_bad_playback_options_are_refused(argv, capsys):
    with pytest.raises((SystemExit, argparse.ArgumentError)):
        parse(*argv)


def test_settle_needs_flow_control(ros_env):
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(TINY_BAG), "--rate", "5", "--settle"],
                          env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "--settle" in done.stderr and "Traceback" not in done.stderr
