"""MKL's threads follow the load (pgo_chordal.core.threads): a busy process beside us takes a core, and every
phase of a PARDISO handle runs on the threads chosen at its analysis."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from pgo_chordal.core import threads
from pgo_chordal.core.linear_solver import PardisoSolver, mkl_runtime


def test_busy_processes_on_every_core_leave_one_thread():
    cpus = threads.usable_cpus()
    threads.others_busy_cores()  # start a window
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cpus)]
    try:
        time.sleep(0.3 + threads._WINDOW_TICKS / 100)
        busy = threads.others_busy_cores()
        assert busy is not None and busy >= cpus - 0.5  # the children's CPU time, not ours
        assert threads.threads_now(None) == 1
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def test_the_policy_can_be_switched_off(monkeypatch):
    monkeypatch.setenv("PGO_ADAPTIVE_THREADS", "0")
    assert threads.threads_now(None) is None


@pytest.mark.skipif(mkl_runtime() is None, reason="needs MKL")
def test_each_pardiso_handle_keeps_the_threads_of_its_analysis(monkeypatch, rng):
    mkl = mkl_runtime()
    mkl.MKL_Get_Max_Threads.restype = ctypes.c_int
    n = 30
    A = rng.normal(size=(n, n))
    full = A @ A.T + n * np.eye(n)
    lower = np.tril(full)
    cols = [np.flatnonzero(lower[:, c]) for c in range(n)]
    rows = np.concatenate(cols)
    indptr = np.concatenate([[0], np.cumsum([c.size for c in cols])])
    values = np.concatenate([lower[c_rows, c] for c, c_rows in enumerate(cols)])
    chosen = iter([1, 2])
    monkeypatch.setattr(threads, "threads_now", lambda cap: next(chosen))
    first, second = PardisoSolver(n, rows, indptr), PardisoSolver(n, rows, indptr)
    first.factorize(values)
    second.factorize(values)
    assert (first.threads, second.threads) == (1, 2)
    assert mkl.MKL_Get_Max_Threads() == 2
    first.factorize(values)
    x = first.solve(np.ones(n))
    assert mkl.MKL_Get_Max_Threads() == 1  # the first handle's phases ran on its own thread count
    np.testing.assert_allclose(full @ x, np.ones(n), rtol=1e-10)
    mkl.MKL_Set_Num_Threads_Local(ctypes.c_int(0))


def test_a_look_within_a_tick_of_the_last_reads_nothing(monkeypatch):
    reads, clock = [], [time.monotonic() + 1.0]
    real = threads._ticks
    monkeypatch.setattr(threads, "_ticks", lambda: reads.append(1) or real())
    monkeypatch.setattr(threads, "time", types.SimpleNamespace(monotonic=lambda: clock[0], sleep=time.sleep))
    threads.others_busy_cores()
    first = len(reads)
    clock[0] += 0.9 * threads._TICK_SECONDS
    figures = {threads.others_busy_cores() for _ in range(50)}
    assert len(reads) == first and len(figures) == 1
    clock[0] += 0.2 * threads._TICK_SECONDS
    threads.others_busy_cores()
    assert len(reads) == first + 1  # a tick after the last read /proc is read again
