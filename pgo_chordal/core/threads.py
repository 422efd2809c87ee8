"""How many threads MKL (PARDISO, and the per-edge kernels on its runtime) should use right now.

On a shared CPU a second thread only pays when a core is free: a parallel region waits at its
barrier for the thread another process has preempted, spinning or not (``KMP_BLOCKTIME``;
docs/performance.md, "Threads on a shared CPU"). So each new PARDISO analysis asks
:func:`threads_now`: as many threads as cores no other process keeps busy, at least one, at most the
cap (``MKL_NUM_THREADS``, :func:`pgo_chordal.core.linear_solver.set_mkl_threads`, else the CPUs this
process may run on).
The load is what other processes kept busy since the last look (``/proc/stat`` less this
process's own CPU time), so a steady competitor counts and a passing one does not. Niced work
(the refinement's own process, :mod:`pgo_chordal.backend.refiner`) does not count while this
process is not niced itself: the scheduler gives its core to our threads when they wake. The
first look in a process counts the runnable threads of other processes (``procs_running`` less
this process's own running threads). ``PGO_ADAPTIVE_THREADS=0`` keeps the cap.
"""

from __future__ import annotations

import os
import time

__all__ = ["others_busy_cores", "others_running", "threads_now", "usable_cpus"]


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def others_running() -> int | None:
    """Runnable threads of other processes at this instant, or ``None`` where ``/proc`` does not tell."""
    try:
        with open("/proc/stat", "rb") as stat:
            total = next(int(line.split()[1]) for line in stat if line.startswith(b"procs_running"))
        own = 0
        for task in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{task}/stat", "rb") as f:
                    text = f.read()
            except OSError:  # the thread ended meanwhile
                continue
            own += text[text.rindex(b")") + 2:text.rindex(b")") + 3] == b"R"
        return max(0, total - own)
    except (OSError, StopIteration, ValueError):
        return None


_WINDOW_TICKS = 20  # CPU-time ticks (1/100 s on Linux) the load is averaged over at least
_TICK_SECONDS = 0.01
_last: tuple[int, int, int] | None = None  # (all CPUs' busy ticks, all ticks, this process's ticks) at the last look
_last_busy: float | None = None
_last_read = -1.0  # time.monotonic() of the last read of /proc


def _ticks() -> tuple[int, int, int] | None:
    try:
        with open("/proc/stat", "rb") as stat:
            fields = [int(x) for x in stat.readline().split()[1:9]]
        with open("/proc/self/stat", "rb") as own:
            text = own.read()
        mine = text[text.rindex(b")") + 2:].split()
        user, nice, system, idle, iowait, irq, softirq, steal = fields
        busy = user + system + irq + softirq + steal
        if os.getpriority(os.PRIO_PROCESS, 0) > 0:  # niced ourselves: our own time is in ``nice``
            busy += nice
        return busy, busy + idle + iowait, int(mine[11]) + int(mine[12])
    except (OSError, ValueError, IndexError):
        return None


def others_busy_cores() -> float | None:
    """Cores other processes kept busy, on average since the last call (at least ``_WINDOW_TICKS`` ago; else the
    last figure), or at this instant (:func:`others_running`, the least of three looks) on the first call.

    Within a tick of the last read the last figure stands without reading ``/proc`` again (its counters move a tick
    at a time): the kernels and every PARDISO analysis ask, several times an iteration.
    """
    global _last, _last_busy, _last_read
    clock = time.monotonic()
    if _last is not None and clock - _last_read < _TICK_SECONDS:
        return _last_busy
    _last_read = clock
    now = _ticks()
    if now is None:
        return None
    if _last is None or now[1] - _last[1] >= _WINDOW_TICKS * usable_cpus():
        if _last is None:
            looks = []
            for _ in range(3):
                looks.append(others_running())
                time.sleep(0.001)
            _last_busy = None if None in looks else float(min(looks))
        else:
            all_ticks = now[1] - _last[1]
            others = (now[0] - _last[0]) - (now[2] - _last[2])
            _last_busy = max(0.0, others) / all_ticks * (os.cpu_count() or 1)
        _last = now
    return _last_busy


def threads_now(cap: int | None) -> int | None:
    """The threads worth using now (module docstring), at most ``cap`` (``None``: :func:`usable_cpus`).

    A core counts as taken when other processes kept it busy at least half the time. ``None`` when
    ``PGO_ADAPTIVE_THREADS=0`` or ``/proc`` does not tell: the caller keeps its setting.
    """
    if os.environ.get("PGO_ADAPTIVE_THREADS", "1") == "0":
        return None
    busy = others_busy_cores()
    if busy is None:
        return None
    cpus = usable_cpus()
    return max(1, min(cap or cpus, cpus - int(busy + 0.5)))
