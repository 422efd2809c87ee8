"""The refinement's own process: the whole-graph Gauss-Newton step a loop closure never waits for.

The refinement (``idle_refinement``, docs/design.md §5.11) is one Gauss-Newton step of the whole graph. At tens of
thousands of keyframes its sparse factorisation takes longer than a loop closure's local run, and it cannot stop
inside it: run in the back-end's process, a closure arriving then waits for the phase to end (the interrupt is
checked between phases), and a closure's run started beside it would share the interpreter and both cores with it.
:class:`RefinementProcess` runs the step in a child process instead, at the lowest CPU priority (``nice`` 19) and
with one MKL thread:

* the child keeps its own copy of the solver's graph: each step sends the vertices and edges added since the last
  one and the edge weights (the graph only grows), so the child's optimizer keeps its projected information and
  factorisation analysis from one step to the next, as the back-end's does;
* :meth:`RefinementProcess.step` sends the estimate and waits for the result, and returns an ``interrupted`` result
  as soon as its interrupt is set: the child is stopped (``SIGSTOP``) where it is, told to stop at its next phase,
  and continued (``SIGCONT``) when the next step is to start, which reads and drops the abandoned step's answer
  first. The closure's run so starts at once and has the machine to itself: a niced child still computing would
  take no CPU time from it but would share the memory bandwidth and caches (docs/performance.md, "A loop closure
  during the refinement");
* a child that cannot start, or dies, is reported (:attr:`RefinementProcess.failure`); the caller runs the
  refinement in its own process from then on.

The child runs :meth:`~pgo_chordal.core.solver.Optimizer.optimize` of the same code on the same graph, estimate and
options: the step is the one the back-end's process would take (up to the summation order of a different thread
count).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import weakref
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.solver import STATUS_FATAL, STATUS_INTERRUPTED, OptimizationResult, Optimizer, SolverOptions

__all__ = ["RefinementProcess"]

POLL_SECONDS = 0.002
"""How often a step waiting for its answer looks at its interrupt: the most a loop closure waits for it."""

_NICE = 19
_STOP_SECONDS = 2.0
_CHILD = (
    "import ctypes, os, signal, sys\n"
    "try:\n"  # Linux: killed with the thread that started it (the keeper: as long as the parent process lives)
    "    ctypes.CDLL(None).prctl(1, signal.SIGKILL)\n"  # PR_SET_PDEATHSIG
    "except (AttributeError, OSError):\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[2]):\n"  # the parent ended before the line above
    "    sys.exit(0)\n"
    "from pgo_chordal.backend.refiner import serve\n"
    "serve(int(sys.argv[1]))\n")


@dataclass
class _Delta:
    """What the child's graph gains before a step: vertices ``[vertices_before, N)`` and edges ``[edges_before, M)``
    (ids = indices), and every edge's weight."""

    vertices_before: int
    edges_before: int
    fixed: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    measurement_rotations: np.ndarray
    measurement_translations: np.ndarray
    information: np.ndarray
    kinds: np.ndarray
    weights: np.ndarray


def _delta(graph: PoseGraph, vertices_before: int, edges_before: int) -> _Delta:
    e = slice(edges_before, graph.num_edges)
    return _Delta(vertices_before, edges_before, graph.fixed[vertices_before:], graph.edge_i[e], graph.edge_j[e],
                  graph.measurement_rotations[e], graph.measurement_translations[e], graph.information[e],
                  graph.edge_kinds[e], graph.edge_weights)


def _grown(graph: PoseGraph | None, delta: _Delta, R: np.ndarray, t: np.ndarray) -> PoseGraph | None:
    """``graph`` with ``delta`` applied (a new graph when it starts from nothing); ``None`` when ``graph`` is not the
    one the delta was made for."""
    n = R.shape[0]
    if delta.vertices_before == 0 and delta.edges_before == 0:
        return PoseGraph.from_arrays(np.arange(n), R, t, delta.fixed, delta.edge_i, delta.edge_j,
                                     delta.measurement_rotations, delta.measurement_translations, delta.information,
                                     delta.kinds, delta.weights)
    if graph is None or graph.num_vertices != delta.vertices_before or graph.num_edges != delta.edges_before:
        return None
    for k in range(delta.vertices_before, n):
        graph.add_vertex(k, R[k], t[k], fixed=bool(delta.fixed[k - delta.vertices_before]))
    for k in range(delta.edge_i.size):
        graph.add_edge(int(delta.edge_i[k]), int(delta.edge_j[k]), delta.measurement_rotations[k],
                       delta.measurement_translations[k], delta.information[k], kind=int(delta.kinds[k]))
    differs = np.flatnonzero(graph.edge_weights != delta.weights)
    graph.set_edge_weight(differs, delta.weights[differs])
    return graph


def serve(fd: int) -> None:
    """The child (``python -c``, not :mod:`multiprocessing`'s start methods, which import the parent's main module):
    apply each step's delta, take the step, answer ``(kind, step, payload)`` on the socket ``fd``; ends at ``stop``
    or when the parent is gone (its end of the socket closes: ``recv`` ends, and a step going on stops, as for
    ``abandon``; a child the parent had stopped is killed by the kernel, ``PR_SET_PDEATHSIG``). A step stops at its
    next phase once anything is there to read: the parent sends nothing during a step but ``abandon`` (or
    ``stop``)."""
    from pgo_chordal.core.linear_solver import set_mkl_threads
    set_mkl_threads(1)
    connection = Connection(fd)
    graph: PoseGraph | None = None
    optimizer: Optimizer | None = None
    try:
        connection.send(("ready", 0, os.getpid()))
        while True:
            message = connection.recv()
            if message[0] == "stop":
                return
            if message[0] == "abandon":  # came after the step had ended
                continue
            _, step, delta, R, t, options = message
            try:
                grown = _grown(graph, delta, R, t)
                if grown is None:
                    graph = optimizer = None
                    connection.send(("desync", step, None))
                    continue
                if grown is not graph:
                    graph, optimizer = grown, Optimizer(options)
                result = optimizer.optimize(graph, R, t, options=options, interrupt=connection.poll)
                reply = ("result", step, result)
            except Exception as exc:  # the parent reports it as the optimiser's
                graph = optimizer = None
                reply = ("error", step, f"{type(exc).__name__}: {exc}")
            connection.send(reply)
    except (EOFError, OSError):  # the parent closed its end: nothing to answer
        return


class _Broken(Exception):
    pass


def _stop(process: subprocess.Popen, connection: Connection, keeper: threading.Event) -> None:
    _signal(process, "SIGCONT")
    with contextlib.suppress(Exception):
        connection.send(("stop",))
    with contextlib.suppress(Exception):
        try:
            process.wait(_STOP_SECONDS)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(_STOP_SECONDS)
    with contextlib.suppress(Exception):
        connection.close()
    keeper.set()


def _signal(process: subprocess.Popen, name: str) -> None:
    """Send the signal ``name`` to ``process`` if the platform has it and the process runs."""
    number = getattr(signal, name, None)
    if number is not None and process.poll() is None:
        with contextlib.suppress(OSError):
            os.kill(process.pid, number)


class RefinementProcess:
    """A child process that takes whole-graph Gauss-Newton steps of the graphs it is sent (module docstring).

    Started at the first :meth:`step`; one caller thread at a time. :meth:`close` (or the object's collection, or
    the parent's exit) ends the child.
    """

    def __init__(self) -> None:
        self._process: subprocess.Popen | None = None
        self._connection: Connection | None = None
        self._finalizer = None
        self._ready = False
        self._step = 0
        self._outstanding = False  # the last step's answer is still to come (the step was abandoned)
        self._paused = False  # the child was stopped (SIGSTOP) when a step was interrupted
        self._sent: tuple[PoseGraph, int, int] | None = None  # the graph the child holds, its vertices and edges
        self.failure = ""
        """Why the child is not used (empty while it is)."""
        self.steps = 0
        """Steps the child answered."""
        self.stepping = False
        """A step was sent to the child and :meth:`step` waits for its answer."""

    @property
    def pid(self) -> int | None:
        """The child's process id (``None`` before the first step or after :meth:`close`)."""
        return None if self._process is None else self._process.pid

    def step(self, graph: PoseGraph, rotations: np.ndarray, translations: np.ndarray, options: SolverOptions,
             interrupt: threading.Event) -> OptimizationResult | None:
        """:meth:`Optimizer.optimize` of ``graph`` from ``(rotations, translations)`` with ``options``, in the child.

        ``graph`` only grows between calls (vertices and edges appended, weights changed); another graph object
        starts the child's copy afresh. Returns an ``interrupted`` result within :data:`POLL_SECONDS` of
        ``interrupt`` being set, while the child is still starting, finishing an abandoned step, or stepping; an
        exception in the child's optimiser as a ``fatal`` result; ``None`` when the child cannot be used
        (:attr:`failure` says why).
        """
        if self.failure:
            return None
        try:
            if self._process is None:
                self._start()
            if not self.settle(interrupt) or interrupt.is_set():
                self._pause()
                return OptimizationResult.not_run(STATUS_INTERRUPTED, "interrupted while the refinement's process "
                                                  "finished its last step", options, rotations, translations)
            for _ in range(2):  # a child that lost track of the graph is sent the whole of it once
                self._step += 1
                n, m = graph.num_vertices, graph.num_edges
                sent = self._sent
                fresh = sent is None or sent[0] is not graph or sent[1] > n or sent[2] > m
                delta = _delta(graph, 0, 0) if fresh else _delta(graph, sent[1], sent[2])
                self._sent = None
                self._connection.send(("step", self._step, delta, rotations, translations, options))
                self._sent = (graph, n, m)
                self.stepping = True
                try:
                    answer = self._answer(interrupt)
                finally:
                    self.stepping = False
                if answer is None:
                    self._connection.send(("abandon", self._step))
                    self._outstanding = True
                    self._pause()
                    return OptimizationResult.not_run(STATUS_INTERRUPTED, "interrupted: a run became due while the "
                                                      "refinement's process stepped", options, rotations,
                                                      translations)
                kind, payload = answer
                if kind == "result":
                    self.steps += 1
                    return payload
                self._sent = None
                if kind == "error":
                    return OptimizationResult.not_run(STATUS_FATAL, f"optimiser raised {payload} (refinement's "
                                                      "process)", options, rotations, translations)
            raise _Broken("the child lost track of the graph sent to it whole")
        except (_Broken, OSError, EOFError, ValueError, subprocess.SubprocessError) as exc:
            self.failure = f"{type(exc).__name__}: {exc}"
            self.close()
            return None

    def _start(self) -> None:
        ours, theirs = socket.socketpair()
        # the package this process runs, wherever it was imported from
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [package_root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        started, keeper = threading.Event(), threading.Event()
        box: dict = {}

        def keep() -> None:
            # the child's PR_SET_PDEATHSIG follows the thread that started it: this one, alive until the child ends
            try:
                box["process"] = subprocess.Popen(
                    [sys.executable, "-c", _CHILD, str(theirs.fileno()), str(os.getpid())],
                    pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
            except (OSError, subprocess.SubprocessError) as exc:
                box["error"] = exc
            finally:
                theirs.close()
                started.set()
            keeper.wait()

        threading.Thread(target=keep, name="pgo_chordal refinement keeper", daemon=True).start()
        started.wait()
        if "error" in box:
            keeper.set()
            raise box["error"]
        process = box["process"]
        with contextlib.suppress(OSError):  # from its first import on: the child's work yields to everyone's
            os.setpriority(os.PRIO_PROCESS, process.pid, _NICE)
        self._process, self._connection = process, Connection(ours.detach())
        self._finalizer = weakref.finalize(self, _stop, process, self._connection, keeper)

    def _pause(self) -> None:
        """Stop the child while it still works (starting, or ending an abandoned step): the closure's run that
        interrupted the step then has the cores, memory bandwidth and caches alone (nice alone leaves it sharing
        the last two). :meth:`settle` continues it."""
        if self._process is not None and (self._outstanding or not self._ready):
            _signal(self._process, "SIGSTOP")
            self._paused = True

    def settle(self, interrupt: threading.Event) -> bool:
        """Wait (interruptibly) until the child is ready for a step: started, the abandoned step's answer read.
        False when ``interrupt`` was set first."""
        if self._paused:
            _signal(self._process, "SIGCONT")
            self._paused = False
        while not self._ready or self._outstanding:
            if interrupt.is_set():
                return False
            if not self._connection.poll(POLL_SECONDS):
                continue
            kind, step, payload = self._connection.recv()
            if kind == "ready":
                self._ready = True
            elif step == self._step:
                self._outstanding = False
        return True

    def _answer(self, interrupt: threading.Event) -> tuple[str, object] | None:
        """The answer to the current step, or ``None`` when ``interrupt`` was set first."""
        while True:
            if self._connection.poll(POLL_SECONDS):
                kind, step, payload = self._connection.recv()
                if step == self._step:
                    return kind, payload
                continue
            if interrupt.is_set():
                return None

    def close(self) -> None:
        """End the child (a step going on in it is dropped)."""
        if self._finalizer is not None:
            self._finalizer()
        self._process = self._connection = self._finalizer = None
        self._ready = self._outstanding = self._paused = False
        self._sent = None
