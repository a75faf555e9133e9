"""The service's side of the planner pool: search options, admission, job ids, headers.

Shared by the route desk and the task book; thread-safe (route requests run
on the transport's threads, tasks on the control thread).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from datetime import datetime
from typing import Any

from dispatcher.errors import BadRequest, Overloaded
from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome
from dispatcher.protocol import Header
from dispatcher.service.expiry import DeadlineWatch, Once
from dispatcher.site import Site
from planner import Cell, PlanOptions, Terrain, VehicleProfile
from planner.errors import PlannerError

__all__ = ["Headers", "Planning"]


class Headers:
    """Message headers of one sender: a sequence number that grows, and the clock's stamp."""

    def __init__(self, sender: str, clock: Callable[[], datetime]) -> None:
        self.sender = sender
        self.clock = clock
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def next(self) -> Header:
        with self._lock:
            seq = next(self._seq)
        return Header(sender=self.sender, seq=seq, stamp=self.clock())

    def next_fields(self) -> tuple[str, int, datetime]:
        """``(sender, seq, stamp)`` of the next header, for an encoder that writes it itself."""
        with self._lock:
            seq = next(self._seq)
        return self.sender, seq, self.clock()


class Planning:
    """Options, admission and submission of planning jobs.

    Parameters
    ----------
    site, pool
        The site (its planner defaults) and the pool that plans.
    queue_bound
        Jobs in flight at most; past it :meth:`admit` raises ``overloaded``.
    request_timeout_s
        A route request not planned within this time (or its own ``timeout_s``,
        if sooner) is not planned: its client has stopped waiting.
    max_expansions_cap, plan_timeout_s
        Server limits: a request's budget is clamped to them. A request that
        names no ``max_expansions`` gets the site's
        :meth:`~dispatcher.site.PlannerDefaults.expansion_budget`.
    """

    def __init__(self, site: Site, pool: PlannerPool, *, queue_bound: int,
                 max_expansions_cap: int | None, plan_timeout_s: float,
                 request_timeout_s: float = 10.0) -> None:
        self.site = site
        self.pool = pool
        self.queue_bound = queue_bound
        self.max_expansions_cap = max_expansions_cap
        self.plan_timeout_s = plan_timeout_s
        self.request_timeout_s = request_timeout_s
        self.default_budget = site.planner.expansion_budget(site.terrain.shape)
        self._job_ids = itertools.count(1)
        self._memo: dict[tuple[Any, ...], PlanOptions] = {}
        self.deadlines = DeadlineWatch()  # its thread starts with the first deadline
        self._admitting = threading.Lock()  # admission and submission as one step

    def options(self, algorithm: str | None = None, alpha: Any = None,
                heuristic: str | None = None, max_expansions: int | None = None,
                mode: str | None = None) -> PlanOptions:
        """The site's planner defaults, overridden by a request, clamped to server limits.

        Memoised by the request's values (PlanOptions is immutable; a few
        distinct combinations recur), so the hot path builds none.

        Raises
        ------
        dispatcher.errors.BadRequest
            A value the planner refuses, with its field.
        """
        memo_key = (algorithm, alpha, heuristic, max_expansions, mode)
        known = self._memo.get(memo_key)
        if known is not None:
            return known
        budget = max_expansions or self.default_budget
        if self.max_expansions_cap is not None:
            budget = min(budget, self.max_expansions_cap)
        try:
            options = self.site.planner.options(
                algorithm=algorithm, alpha=alpha, heuristic=heuristic, max_expansions=budget,
                max_time_s=min(self.site.planner.max_time_s, self.plan_timeout_s), mode=mode)
        except PlannerError as exc:
            raise BadRequest(exc.message, field=exc.field) from exc
        if len(self._memo) < 1024:  # bounded: budgets are client-chosen numbers
            self._memo[memo_key] = options
        return options

    def admit(self, jobs: int = 1) -> None:
        """Raise ``overloaded`` unless ``jobs`` more plans fit under the queue bound."""
        in_flight = self.pool.in_flight()
        if in_flight + jobs > self.queue_bound:
            raise Overloaded(f"{in_flight} plans in flight (bound {self.queue_bound}); "
                             f"retry shortly")

    def submit(self, terrain: Terrain, start: Cell, goal: Cell, profile: VehicleProfile,
               options: PlanOptions, done: Callable[[PlanOutcome], None], *,
               deadline: float | None = None, admit: bool = False) -> None:
        """Plan ``start`` to ``goal`` on ``terrain``; ``done`` runs on a pool thread.

        ``deadline`` (``time.monotonic()``): not planned past it (see :class:`PlanJob`),
        and answered ``timeout`` at it if still waiting (:mod:`dispatcher.service.expiry`).
        ``admit``: :meth:`admit` first, in one step with the submission (requests on
        several threads at once cannot all pass the bound).
        """
        job_id = next(self._job_ids)
        once = Once(done) if deadline is not None else done
        job = PlanJob(job_id=job_id, terrain_version=terrain.version, start=start, goal=goal,
                      profile=profile, options=options, deadline=deadline)
        with self._admitting:
            if admit:
                self.admit()
            self.pool.submit(job, once)
        if deadline is not None:
            assert isinstance(once, Once)
            self.deadlines.add(deadline, job_id, once)

    def deadline(self, client_timeout_s: float | None) -> float:
        """When a route request stops being worth planning: the client's wait, capped by
        the server's ``request_timeout_s``."""
        wait = self.request_timeout_s if client_timeout_s is None else min(
            client_timeout_s, self.request_timeout_s)
        return time.monotonic() + wait
