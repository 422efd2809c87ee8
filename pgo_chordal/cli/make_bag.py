"""``pgo-chordal make-bag [--out bags/] [--seed S]``: regenerate the sample bags with the simulator.

Bags written (rosbag2-compatible MCAP files, :mod:`msg_adapters.bag`):

* ``garage_sim.mcap`` -- the default garage drive (:class:`pgo_chordal.sim.simulator.SimConfig`):
  three floors joined by ramps, about 750 m in 4.6 minutes, ~720 keyframes at 1 m, ~45
  loop closures, default (lidar-like) noise;
* ``garage_tiny.mcap`` -- :data:`pgo_chordal.sim.simulator.TINY_CONFIG`: two floors, about 200 m,
  for fast tests;
* ``garage_outliers.mcap`` -- ``garage_sim.mcap``'s drive (same configuration and seed, so the
  same odometry, ground truth and 45 correct loop closures) plus 5 wrong ones, 10% of all
  (``SimConfig.wrong_loop_closure_fraction = 0.1``: random keyframe pairs, metres and tens of
  degrees off, with the normal loop-closure covariance).

Topics (docs/design.md §4):

* ``/odom`` ``nav_msgs/Odometry`` at the simulation rate (20 Hz): the cumulative
  odometry pose of ``base_link`` in ``odom``; its pose covariance is the sum of the
  increments' covariances so far along the odom axes
  (:attr:`pgo_chordal.sim.simulator.SimulatedRun.odom_pose_covariance`), so the difference between
  two messages' covariances, rotated into the earlier pose's frame, is that of the motion
  between them (the back-end's ``odometry_covariance_source = "message"``);
* ``/loop_closure`` ``geometry_msgs/PoseWithCovarianceStamped``: ``header.stamp = t_j``,
  ``header.frame_id = "base_link@<sec>.<nanosec>"`` of ``t_i``, pose ``X_i^-1 X_j``,
  logged ``loop_latency_s`` after ``t_j``;
* ``/ground_truth`` ``nav_msgs/Odometry``: the true pose of ``base_link`` in ``world``
  (``world`` and ``odom`` coincide at the first sample), no covariance.

Every stamp comes from the simulation's fixed epoch and nothing else varies. Each bag also
carries an MCAP metadata record ``pgo_chordal.sim`` with the seed and configuration it was made
from.

Reproducibility: numpy's SIMD loops and OpenBLAS's kernels are chosen by the CPU at run time
(AVX-512 on one x86-64 machine, AVX2 on another), and their roundings differ: composed over a
drive, odometry poses differ by up to 1e-11 between an Intel and an AMD machine. ``make-bag``
therefore simulates in a child process whose numerics are pinned to code paths that every
x86-64 CPU runs (:func:`pinned_numerics_environment`): numpy's baseline loops and OpenBLAS's
``Prescott`` kernels, one thread. With the same package versions the files are then the same
bytes on any x86-64 CPU; the message values are what ``test_sim.py`` checks against the
committed bags, to a stated tolerance (zstd frames may differ with another zstd version).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from pgo_chordal.sim.simulator import TINY_CONFIG, SimConfig, SimulatedRun, simulate

WRONG_LOOP_CLOSURE_FRACTION = 0.1

DEFAULT_SEED = 7

ODOM_TOPIC = "/odom"
LOOP_CLOSURE_TOPIC = "/loop_closure"
GROUND_TRUTH_TOPIC = "/ground_truth"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
WORLD_FRAME = "world"

# set in the child process that simulates with pinned numerics
PINNED_NUMERICS_VARIABLE = "PGO_CHORDAL_PINNED_NUMERICS"

SAMPLE_BAGS: dict[str, SimConfig] = {
    "garage_sim.mcap": SimConfig(),
    "garage_tiny.mcap": TINY_CONFIG,
    "garage_outliers.mcap": dataclasses.replace(SimConfig(), wrong_loop_closure_fraction=WRONG_LOOP_CLOSURE_FRACTION),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="bags", help="directory to write the bags into (default: bags/)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulation seed (default: {DEFAULT_SEED})")


def config_summary(run: SimulatedRun) -> dict[str, str]:
    """Seed and configuration of a run as MCAP metadata (string values; arrays as JSON lists)."""
    def plain(value):
        if isinstance(value, np.ndarray):
            return value.tolist()
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return list(value)
        return value

    return {"seed": str(run.seed), "config": json.dumps(plain(run.config), sort_keys=True),
            "samples": str(run.num_samples), "keyframes": str(run.keyframe_indices.shape[0]),
            "loop_closures": str(len(run.loop_closures))}


def write_run_bag(run: SimulatedRun, path: str | Path) -> int:
    """Write a simulated run to a bag (topics in the module docstring); returns the message count.

    Messages are written in log-time order; at equal log times odometry comes before
    ground truth, and both before a loop closure.
    """
    from msg_adapters.bag import BagWriter
    from msg_adapters.loop_closure import loop_closure_message
    from msg_adapters.odometry import odometry_message

    loops = run.loop_closures
    order = np.argsort(loops.publish_stamp_ns, kind="stable")
    loop_at = np.searchsorted(run.stamps_ns, loops.publish_stamp_ns[order], side="right")  # after sample k-1
    odom_cov = run.odom_pose_covariance
    with BagWriter(path) as bag:
        bag.add_metadata("pgo_chordal.sim", config_summary(run))
        bag.register_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry")
        bag.register_topic(LOOP_CLOSURE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped")
        bag.register_topic(GROUND_TRUTH_TOPIC, "nav_msgs/msg/Odometry")
        next_loop = 0
        for k, stamp in enumerate(run.stamps_ns.tolist()):
            while next_loop < len(order) and loop_at[next_loop] <= k:
                _write_loop(bag, loops, int(order[next_loop]), loop_closure_message)
                next_loop += 1
            bag.write(ODOM_TOPIC, odometry_message(stamp, run.odom_R[k], run.odom_t[k], ODOM_FRAME, BASE_FRAME,
                                                   odom_cov[k]), stamp)
            bag.write(GROUND_TRUTH_TOPIC, odometry_message(stamp, run.gt_R[k], run.gt_t[k], WORLD_FRAME,
                                                           BASE_FRAME), stamp)
        for m in order[next_loop:].tolist():
            _write_loop(bag, loops, m, loop_closure_message)
        return bag.message_count


def _write_loop(bag, loops, m: int, loop_closure_message) -> None:
    msg = loop_closure_message(int(loops.stamp_i_ns[m]), int(loops.stamp_j_ns[m]), loops.R[m], loops.t[m],
                               loops.covariance_standard[m], BASE_FRAME)
    bag.write(LOOP_CLOSURE_TOPIC, msg, int(loops.publish_stamp_ns[m]))


def pinned_numerics_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default ``os.environ``) with numpy and OpenBLAS pinned to CPU-independent code paths.

    Both read these variables when they are loaded, hence a child process: numpy's
    ``NPY_DISABLE_CPU_FEATURES`` turns off every run-time dispatched SIMD target (its baseline
    loops remain, the same on every CPU of the architecture); on x86-64 ``OPENBLAS_CORETYPE``
    selects OpenBLAS's SSE3 ``Prescott`` kernels, which every x86-64 CPU runs; one BLAS thread.
    """
    env = dict(os.environ if base is None else base)
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__ as dispatched
    except ImportError:  # another numpy layout: its defaults stay
        dispatched = []
    if dispatched:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(dispatched)
    if platform.machine().lower() in ("x86_64", "amd64"):
        env["OPENBLAS_CORETYPE"] = "Prescott"
    env["OPENBLAS_NUM_THREADS"] = "1"
    env[PINNED_NUMERICS_VARIABLE] = "1"
    return env


def make_sample_bags(out: str | Path, seed: int = DEFAULT_SEED) -> list[Path]:
    """Simulate and write every bag of :data:`SAMPLE_BAGS` into ``out``; returns their paths.

    Runs in this process with its numerics as they are: :func:`run` calls it in a child process
    with :func:`pinned_numerics_environment`.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, config in SAMPLE_BAGS.items():
        path = out / name
        write_run_bag(simulate(config, seed), path)
        paths.append(path)
    return paths


def run(args: argparse.Namespace) -> int:
    if os.environ.get(PINNED_NUMERICS_VARIABLE) != "1":
        command = [sys.executable, "-m", "pgo_chordal.cli", "make-bag", "--out", str(args.out), "--seed",
                   str(args.seed)]
        return subprocess.run(command, env=pinned_numerics_environment(), check=False).returncode
    for path in make_sample_bags(args.out, args.seed):
        print(f"{path}: {path.stat().st_size / 1e6:.2f} MB")
    return 0
