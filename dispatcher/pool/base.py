"""What every planner pool shares: jobs, outcomes, the pool interface, the one planning call.

Every submitted job gets exactly one :class:`PlanOutcome`, passed to its
``done`` callback: a :class:`~planner.search.PlanResult` with the route's
encoded part (:func:`dispatcher.protocol.route_body.planned_part`, the only
encoder of a route's planned fields), or a protocol
:class:`~dispatcher.protocol.Error` mapped by :func:`dispatcher.errors.to_error`
(``unreachable``, ``start_blocked``, ``timeout`` for a spent budget, ...).
Callbacks run on a pool thread. They must be quick (answer a query, post to
an inbox), may call :meth:`~PlannerPool.submit`, and must not call
:meth:`~PlannerPool.close`.

Terrain versions. A job names the version it was resolved against
(``PlanJob.terrain_version``). :meth:`~PlannerPool.submit` accepts only the
current version; any other gets ``conflict`` ("terrain version X is no longer
current"). Jobs accepted before a :meth:`~PlannerPool.set_terrain` still run
on the version they name.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any

import numpy as np

from dispatcher.errors import to_error
from dispatcher.pool.fields import FieldKeeper
from dispatcher.protocol import Error, ErrorCode
from dispatcher.protocol.route_body import planned_part
from planner.answer import answer
from planner.fields import build_field, route_from_field
from planner.search import PlanOptions, PlanResult, plan
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = ["Done", "PlanJob", "PlanOutcome", "PlannerPool", "warm_kernels"]

log = logging.getLogger(__name__)

Done = Callable[["PlanOutcome"], None]


@dataclass(frozen=True)
class PlanJob:
    """One route to plan on the terrain version the caller resolved it against."""

    job_id: int
    terrain_version: str
    start: Cell  # (col, row)
    goal: Cell
    profile: VehicleProfile
    options: PlanOptions
    deadline: float | None = None
    """``time.monotonic()`` past which nobody waits for it: not planned then (``timeout``)."""


@dataclass(frozen=True)
class PlanOutcome:
    """The answer to one :class:`PlanJob`: ``result`` and ``planned_json``, or ``error``.

    ``queued_ms`` runs from submit to the start of planning, ``worker_ms``
    from there to the result; ``worker`` names who planned it (``"pid 4242"``
    for a worker process, the thread name in a thread pool; empty when the
    pool answered without planning). ``planned_json`` is the result's part of a
    Route's JSON, encoded on the pool's thread so the service's threads
    encode no waypoints.
    """

    job_id: int
    result: PlanResult | None
    error: Error | None
    queued_ms: float
    worker_ms: float
    worker: str = ""
    planned_json: bytes | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def conflict(job: PlanJob) -> Error:
    """The error for a job naming a terrain version the pool no longer serves."""
    return Error(code=ErrorCode.CONFLICT,
                 message=f"terrain version {job.terrain_version} is no longer current")


class PlannerPool(ABC):
    """Where the service sends planning jobs; see the module docstring for the rules."""

    workers: int
    fields: FieldKeeper | None = None
    """The keeper of the current terrain's distance fields, if this pool's planners read them."""

    @abstractmethod
    def submit(self, job: PlanJob, done: Done) -> None:
        """Queue ``job``; ``done(outcome)`` is called once, on a pool thread.

        Raises ``RuntimeError`` once :meth:`close` has begun.
        """

    @abstractmethod
    def set_terrain(self, terrain: Terrain) -> None:
        """Make ``terrain`` the current version; the old one is released when unused."""

    @abstractmethod
    def in_flight(self) -> int:
        """Jobs accepted and not yet answered."""

    @abstractmethod
    def close(self) -> None:
        """Refuse new jobs, answer the accepted ones, stop (idempotent)."""

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def call_done(done: Done, outcome: PlanOutcome) -> None:
    """Run a job's callback; a callback that raises is logged, never propagated."""
    try:
        done(outcome)
    except Exception:
        log.exception("done callback of job %s raised", outcome.job_id)


def plan_job(terrain: Terrain | None, job: PlanJob) -> tuple[PlanResult | None, Error | None]:
    """Plan ``job`` (``terrain`` None: its version is not available); never raises.

    Planned by :func:`planner.answer.answer`: from the terrain's distance fields
    where they serve (``exact`` with a field at an endpoint), else by search.
    A job whose deadline has passed is not planned (``timeout``); one with a
    deadline sooner than its search's time limit searches until the deadline.
    """
    if terrain is None:
        return None, conflict(job)
    options = job.options
    if job.deadline is not None:
        left = job.deadline - time.monotonic()
        if left <= 0:
            return None, Error(code=ErrorCode.TIMEOUT,
                               message="the request's time ran out while it waited to be "
                                       "planned; not planned")
        if options.max_time_s is None or left < options.max_time_s:
            options = replace(options, max_time_s=left)
    try:
        return answer(terrain, job.start, job.goal, job.profile, options), None
    except Exception as exc:
        return None, to_error(exc, context=f"job {job.job_id}, terrain {job.terrain_version}")


def outcome_of(job: PlanJob, result: PlanResult | None, error: Error | None, *,
               submitted: float, started: float, worker_ms: float,
               worker: str) -> PlanOutcome:
    """The job's outcome, with the route encoded (an encoding failure becomes the error).

    ``submitted`` and ``started`` are ``time.monotonic()`` readings (one clock
    for every process on the host).
    """
    planned = None
    if result is not None:
        try:
            planned = planned_part(result)
        except Exception as exc:
            result, error = None, to_error(exc, context=f"encoding the route of job {job.job_id}")
    return PlanOutcome(job.job_id, result, error, max(0.0, (started - submitted) * 1e3),
                       worker_ms, worker, planned)


def warm_kernels() -> None:
    """Load every planner kernel variant (compiling each once into numba's cache).

    Runs one tiny search per heuristic variant of each kernel. Call it before
    the first request (and in the parent before starting worker processes, so
    they load a warm cache instead of all compiling at once: a few seconds each).
    """
    z = np.zeros((5, 5))
    blocked = np.zeros((5, 5), dtype=bool)
    blocked[2, 2] = True
    t = Terrain(z, blocked)
    variants: list[dict[str, Any]] = [
        {"algorithm": "astar"},                        # fixed alpha
        {"algorithm": "astar", "alpha": "dynamic"},    # obstacle mask
        {"algorithm": "exact"},                        # admissible heuristic
        {"algorithm": "bidirectional"},
        {"algorithm": "improved"},
        {"algorithm": "bidirectional", "heuristic": "elevation"}]
    for variant in variants:
        plan(t, (0, 0), (4, 4), options=PlanOptions(**variant))
    route_from_field(build_field(t, (4, 4)), t, (0, 0))

