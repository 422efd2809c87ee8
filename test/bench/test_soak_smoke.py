"""``scripts/soak.py`` end to end on the tiny garage (one route, --fast), and its analysis functions.

The end-to-end run checks the soak's invariants as the real script reports them: every message
of the bag published was received and taken by the node (no drop), the node's RSS was sampled
with its diagnostics, every optimisation record was observed (one latency per accepted loop
closure), the JSON was written. The analysis functions are checked against known truth: the RSS
fit recovers a line exactly, and a drop is detected.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import soak  # noqa: E402  (scripts/soak.py)


@pytest.fixture(scope="module")
def tiny_soak(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak")
    completed = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "soak.py"), "--tiny", "--repeats", "1", "--out", str(out),
         "--sample-period", "0.1", "--fit-from", "50", "--figures", str(out / "figures")],
        capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return out, json.loads((out / "soak.json").read_text())


def test_no_message_dropped(tiny_soak):
    _, result = tiny_soak
    replay, bag = result["replay"], result["bag"]
    # the bag's odometry samples and loop closures, all published, all received, all taken
    assert replay["messages_published"] == bag["samples"] + bag["loop_closures"]
    assert replay["odometry_received"] == bag["samples"]
    assert replay["loop_closures_received"] == bag["loop_closures"]
    assert result["checks"]["messages_taken_last_diagnostics"] == replay["messages_published"]
    assert result["checks"]["no_drop"] is True
    assert replay["odometry_rejected"] == 0


def test_rss_sampled_with_diagnostics(tiny_soak):
    _, result = tiny_soak
    samples = result["samples"]
    assert len(samples) >= 10
    assert result["node_pid"] is not None
    rss = np.array([s["rss_bytes"] for s in samples])
    assert np.all(rss > 20 * 2**20)  # a Python + rclpy process, not a stray pid
    keyframes = [s["keyframes"] for s in samples if s["keyframes"] is not None]
    assert 0 < keyframes[-1] <= result["replay"]["keyframes"]
    assert all(a <= b for a, b in zip(keyframes, keyframes[1:]))  # diagnostics in order, graph only grows
    assert result["rss_fit"]["samples"] >= 3 and "b_bytes_per_keyframe" in result["rss_fit"]


def test_every_optimisation_observed(tiny_soak):
    _, result = tiny_soak
    replay = result["replay"]
    # a refinement (the idle whole-graph pass) publishes its record too; the node counts it apart
    refinements = [r for r in result["optimizations"] if r["refinement"]]
    runs = [r for r in result["optimizations"] if not r["refinement"]]
    assert len(runs) == replay["optimizations"] > 0
    assert len(refinements) == replay["refinements"]
    assert not any(r["latency_ms"] for r in refinements)
    latencies = [x for r in runs for x in r["latency_ms"]]
    assert len(latencies) == replay["loop_closures_accepted"] == result["bag"]["loop_closures"]
    assert max(latencies) == pytest.approx(replay["latency_ms_max"], abs=1e-2)  # 3 decimals on the topic


def test_json_and_figures_written(tiny_soak):
    out, result = tiny_soak
    assert set(result) >= {"bag", "replay", "samples", "optimizations", "rss_fit", "checks", "rates"}
    for path in result["figures"]:
        assert Path(path).is_file() and Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rss_fit_recovers_a_line():
    samples = [{"keyframes": k, "rss_bytes": 100_000_000 + 3_000 * k + (7 if (k // 10) % 2 else -7)}
               for k in range(0, 2000, 10)]
    fit = soak.fit_rss(samples, fit_from_keyframes=100)
    assert fit["samples"] == 190
    assert fit["b_bytes_per_keyframe"] == pytest.approx(3_000, abs=0.01)
    assert fit["a_bytes"] == pytest.approx(100_000_000, abs=20)
    assert fit["residual_max_abs_bytes"] == pytest.approx(7, abs=0.5)


def test_checks_detect_a_drop():
    result = {"replay": {"messages_published": 100, "odometry_received": 95, "loop_closures_received": 4},
              "final_diagnostics": {"input_messages_taken": "99"}}
    assert soak.checks(result, [])["no_drop"] is False
    result["replay"]["odometry_received"] = 96
    result["final_diagnostics"]["input_messages_taken"] = "100"
    assert soak.checks(result, [])["no_drop"] is True
