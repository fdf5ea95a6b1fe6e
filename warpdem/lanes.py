"""A second host thread for CPU steps (``warpdem.solver.CPU_MESH_LANE``).

Warp's CPU backend runs each launch, and each replay of a CPU graph, on the calling thread, and
releases Python's lock while it runs. A graph replayed on another thread therefore runs at the same
time as one replayed on the main thread: the step's mesh contacts of part of the slots run beside
the particle contacts (see :meth:`warpdem.solver.Solver.lane_stages`).
"""

from __future__ import annotations

import os
import queue
import threading

import warp as wp


class HostLane:
    """One worker thread that replays a graph while the caller goes on: :meth:`start`, then
    :meth:`join` before anything reads what the graph writes. An exception in the replay is
    raised again by :meth:`join`."""

    def __init__(self):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        self._pending = False
        self.pid = os.getpid()
        """The process that made the thread (a forked child has no copy of it)."""
        self._thread = threading.Thread(target=self._run, name="warpdem-host-lane", daemon=True)
        self._thread.start()

    def _run(self):
        while True:
            graph = self._jobs.get()
            try:
                wp.capture_launch(graph)
                self._done.put(None)
            except BaseException as error:  # handed to the caller's join
                self._done.put(error)

    def start(self, graph) -> None:
        """Replay ``graph`` (a CPU graph) on the worker thread."""
        if self._pending:
            raise RuntimeError("HostLane.start: the previous replay was not joined")
        self._pending = True
        self._jobs.put(graph)

    def join(self) -> None:
        """Wait for the replay started last; raise its exception, if it raised one."""
        if not self._pending:
            return
        error = self._done.get()
        self._pending = False
        if error is not None:
            raise error


_LANE: HostLane | None = None
_LANE_LOCK = threading.Lock()


def host_lane() -> HostLane:
    """The process's one worker thread (made at first use, and again in a process forked after
    that; simulations step one at a time on a thread, so they share it)."""
    global _LANE
    with _LANE_LOCK:
        if _LANE is None or _LANE.pid != os.getpid():
            _LANE = HostLane()
        return _LANE
