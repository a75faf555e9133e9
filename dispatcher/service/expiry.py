"""Answers at the deadline: a request still queued when its client stops waiting is told so.

A planning job with a deadline is answered ``timeout`` by this watch's thread
at the deadline if the pool has not answered it by then; whichever answers
first wins (:class:`Once`), so the client gets exactly one answer, in time.
The pool still dequeues the job later and drops it unplanned (its deadline
has passed: :func:`~dispatcher.pool.base.plan_job`), so an overload never
plans for nobody and never answers late.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable

from dispatcher.pool import PlanOutcome
from dispatcher.protocol import Error, ErrorCode

__all__ = ["DeadlineWatch", "Once"]

Done = Callable[[PlanOutcome], None]


class Once:
    """A ``done`` callback that runs for the first outcome only (any thread)."""

    def __init__(self, done: Done) -> None:
        self._done = done
        self._lock = threading.Lock()
        self._called = False

    def __call__(self, outcome: PlanOutcome) -> None:
        with self._lock:
            if self._called:
                return
            self._called = True
        self._done(outcome)


class DeadlineWatch:
    """One thread that answers ``timeout`` for jobs whose deadline has come (bounded by the
    jobs in flight: each entry leaves at its deadline)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, Once, float]] = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def add(self, deadline: float, job_id: int, done: Once) -> None:
        """Answer ``done`` with ``timeout`` at ``deadline`` (``time.monotonic()``) unless
        something answered it before."""
        with self._cond:
            if self._thread is None and not self._stopping:
                self._thread = threading.Thread(target=self._loop, name="dispatch-deadlines",
                                                daemon=True)
                self._thread.start()
            heapq.heappush(self._heap, (deadline, next(self._seq), job_id, done,
                                        time.monotonic()))
            if self._heap[0][3] is done:  # the new earliest deadline: the loop waits less now
                self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._stopping and (
                        not self._heap or self._heap[0][0] > time.monotonic()):
                    wait = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cond.wait(wait)
                if self._stopping:
                    return
                _, _, job_id, done, added = heapq.heappop(self._heap)
            queued_ms = (time.monotonic() - added) * 1e3
            done(PlanOutcome(job_id, None, Error(
                code=ErrorCode.TIMEOUT, message="the request's time ran out while it waited "
                                                "to be planned; not planned"),
                queued_ms, 0.0, "", None))
