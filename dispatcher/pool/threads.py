"""The default planner pool: threads of the server process (the numba kernels release the GIL)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor

from dispatcher.pool.base import Done, PlanJob, PlannerPool, call_done, outcome_of, plan_job
from dispatcher.pool.fields import FieldKeeper, FieldPolicy
from planner.graph import move_graph
from planner.terrain import Terrain

__all__ = ["ThreadPool"]


class ThreadPool(PlannerPool):
    """Plan in ``workers`` threads of this process.

    Same outcome semantics as :class:`~dispatcher.pool.processes.ProcessPool`;
    callbacks run on the worker thread that planned. The move graphs of
    ``grade_limits`` (and ``connectivities``) are built when a terrain is set;
    others on first use. With ``fields``, a :class:`~dispatcher.pool.fields.FieldKeeper`
    builds each terrain's distance fields in the background, and the planning
    threads read them (``exact`` routes with a named endpoint, and the optimum
    beside other routes).

    Notes
    -----
    A crash in a kernel (a segfault) takes the whole server down with it; worker
    processes (``--workers N``) isolate that, at the cost of more latency per
    route (the two are compared in bench/results/dispatcher.md).
    """

    def __init__(self, terrain: Terrain, workers: int = 2,
                 grade_limits: Iterable[float] = (0.15,), *,
                 connectivities: Iterable[int] = (8,),
                 fields: FieldPolicy | None = None) -> None:
        if workers < 1:
            raise ValueError(f"a ThreadPool needs at least one worker, got {workers}")
        self.workers = workers
        self._graphs = [(float(g), int(c)) for g in grade_limits for c in connectivities]
        self._prepare(terrain)
        self._terrain = terrain
        self._lock = threading.Lock()
        self._in_flight = 0
        self._closed = False
        self._local = threading.local()
        self._executor = ThreadPoolExecutor(max_workers=workers,
                                            thread_name_prefix="pitdispatch-plan")
        self.fields = FieldKeeper(fields) if fields is not None else None
        if self.fields is not None:
            self.fields.follow(terrain)

    def _prepare(self, terrain: Terrain) -> None:
        for g, c in self._graphs:
            move_graph(terrain, g, c)

    def submit(self, job: PlanJob, done: Done) -> None:
        submitted = time.monotonic()
        with self._lock:
            if self._closed:
                raise RuntimeError("the planner pool is closed")
            terrain = self._terrain if job.terrain_version == self._terrain.version else None
            self._in_flight += 1
            self._executor.submit(self._run, job, terrain, done, submitted)

    def _run(self, job: PlanJob, terrain: Terrain | None, done: Done, submitted: float) -> None:
        started = time.monotonic()
        result, error = plan_job(terrain, job)
        outcome = outcome_of(job, result, error, submitted=submitted, started=started,
                             worker_ms=(time.monotonic() - started) * 1e3,
                             worker=threading.current_thread().name if terrain else "")
        with self._lock:
            self._in_flight -= 1
        self._local.in_callback = True
        try:
            call_done(done, outcome)
        finally:
            self._local.in_callback = False

    def set_terrain(self, terrain: Terrain) -> None:
        self._prepare(terrain)
        with self._lock:
            if self._closed:
                raise RuntimeError("the planner pool is closed")
            self._terrain = terrain
        if self.fields is not None:
            self.fields.follow(terrain)

    def in_flight(self) -> int:
        with self._lock:
            return self._in_flight

    def close(self) -> None:
        if getattr(self._local, "in_callback", False):
            raise RuntimeError("close() from a done callback would wait for itself")
        with self._lock:
            self._closed = True
        if self.fields is not None:
            self.fields.close()
        self._executor.shutdown(wait=True)
