"""A :class:`~fleet_sim.link.DispatchLink` that calls the planner in process: no dispatcher, no bus.

:class:`PlannerLink` answers each named :class:`~dispatcher.protocol.HaulTask`
at once with two :class:`~dispatcher.protocol.Route` messages built from
:func:`planner.plan`, the same planner and vehicle profiles the dispatcher
uses, so simulated travel time still equals the planned ``eta_s``. It says
``done`` as the dispatcher does: on the truck's first state after the haul
leg's TripReport that shows it done with the task
(:meth:`~dispatcher.protocol.TruckState.done_with`: the load dumped). It is
the fast path for benchmarks and what-if runs; the dispatcher's own logic
(truck assignment, conflicts, re-planning on terrain updates) is not in it.

Routes are cached by ``(start cell, goal cell, profile)``: a shift on a site
with a few locations plans each distinct leg once.

Usage::

    link = PlannerLink(builtin_site("demo"))  # then Simulation(trucks, plan, link, ...)
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from typing import Any

from dispatcher.errors import BadRequest, DispatchError, to_error
from dispatcher.protocol import (
    HaulTask,
    Header,
    Point,
    Route,
    TaskStatus,
    TripReport,
    TruckState,
)
from fleet_sim.link import DispatchLink, Incoming, RouteIn, StatusIn
from planner.errors import PlannerError
from planner.search import PlanOptions, PlanResult, plan
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = ["PlannerLink"]

log = logging.getLogger(__name__)

_SENDER = "planner-link"
_EPOCH = datetime(2026, 1, 1, tzinfo=UTC)

RouteKey = tuple[Cell, Cell, VehicleProfile]


class PlannerLink(DispatchLink):
    """Plan named haul tasks in this process with :func:`planner.plan` and answer at once.

    Parameters
    ----------
    site
        A ``dispatcher.site.Site`` (duck-typed, as in :func:`fleet_sim.run.run_shift`):
        ``terrain``, ``profile_for(truck_id, loaded=)`` and ``planner.options()``
        are used.
    options
        Planner options; default the site's planner defaults.
    cache
        Keep each distinct route, keyed by ``(start cell, goal cell, profile)``.
    periodic_states
        Have the simulation build a state per truck every ``state_period_s``
        too. Off by default: nothing here listens between status changes (only
        the last state before a task is read), so they would be built for nobody.

    Notes
    -----
    - Only named tasks (``truck_id`` set, the shift plan's ``mode = "named"``)
      are answered; an unnamed task raises ``ValueError`` in :meth:`send_task`,
      because picking a truck is the dispatcher's job.
    - The ``to_origin`` leg starts at the cell nearest the truck's last
      published :class:`~dispatcher.protocol.TruckState`, as in the dispatcher;
      a task for a truck that has published no state starts nowhere and fails.
    - A planner failure becomes a ``failed`` :class:`TaskStatus` carrying the
      wire error of ``dispatcher.errors.to_error`` (the one mapping), so
      the simulation's retry logic runs as it would against the dispatcher.
    - The terrain is the site's initial one; nothing here applies terrain updates.
    - Everything is delivered synchronously from inside the simulation's own
      calls, so the simulation's inbox holds the answers before its driver
      looks; no threads are involved.
    """

    def __init__(self, site: Any, *, options: PlanOptions | None = None,
                 cache: bool = True, periodic_states: bool = False) -> None:
        self.site = site
        self.periodic_states = periodic_states
        self.terrain: Terrain = site.terrain
        self.options: PlanOptions = (options if options is not None else site.planner.options(
            max_expansions=site.planner.expansion_budget(site.terrain.shape)))
        self.cache_enabled = cache
        self._cache: dict[RouteKey, Route] = {}
        self._deliver: Callable[[Incoming], None] | None = None
        self._last: dict[str, TruckState] = {}
        self._hauled: dict[str, str] = {}  # truck -> task whose haul leg it has driven
        self._profiles: dict[tuple[str, bool], VehicleProfile] = {}
        self._seq = 0
        self.plans = 0
        """Routes planned (cache misses)."""
        self.hits = 0
        """Routes answered from the cache."""

    # -- DispatchLink ---------------------------------------------------------------------
    def start(self, truck_ids: Iterable[str], deliver: Callable[[Incoming], None]) -> None:
        self._deliver = deliver
        for t in truck_ids:
            for loaded in (False, True):
                self._profiles[t, loaded] = self.site.profile_for(t, loaded=loaded)

    def publish_state(self, state: TruckState) -> None:
        self._last[state.truck_id] = state  # the cell is looked up when a task needs it
        task_id = self._hauled.get(state.truck_id)
        if task_id is not None and state.done_with(task_id):
            del self._hauled[state.truck_id]
            self._send(StatusIn(TaskStatus(header=self._header(state.header.stamp),
                                           task_id=task_id, status="done",
                                           truck_id=state.truck_id)))

    def publish_trip(self, trip: TripReport) -> None:
        if trip.leg == "haul" and trip.task_id is not None:
            self._hauled[trip.truck_id] = trip.task_id  # done once the load is dumped

    def send_task(self, task: HaulTask) -> None:
        """Plan both legs of ``task`` and deliver them (or a ``failed`` status).

        Raises
        ------
        ValueError
            If the task names no truck.
        """
        truck = task.truck_id
        if truck is None:
            raise ValueError(f"task {task.task_id}: PlannerLink answers named tasks only "
                             f"(shift mode 'named'); assigning trucks is the dispatcher's job")
        last = self._last.get(truck)
        stamp = last.header.stamp if last is not None else _EPOCH
        try:
            if last is None:
                raise BadRequest(f"truck {truck} has published no state; its start is unknown",
                                 field="truck_id")
            here = self.terrain.cell_of_world(last.x, last.y, field="start")
            origin = self._cell(task.origin, "origin")
            dest = self._cell(task.destination, "destination")
            legs = (("to_origin", here, origin, self._profile(truck, False)),
                    ("haul", origin, dest, self._profile(truck, True)))
            routes = [self._route(task, truck, leg, a, b, prof, stamp)
                      for leg, a, b, prof in legs]
        except (PlannerError, DispatchError) as exc:
            err = to_error(exc, context=f"task {task.task_id}")
            log.warning("task %s for %s failed: %s %s", task.task_id, truck, err.code.value,
                        err.message)
            self._send(StatusIn(TaskStatus(header=self._header(stamp), task_id=task.task_id,
                                           status="failed", truck_id=truck, error=err)))
            return
        for r in routes:
            self._send(RouteIn(truck, r))

    def close(self) -> None:
        self._deliver = None

    # -- helpers --------------------------------------------------------------------------
    @property
    def cached_routes(self) -> int:
        return len(self._cache)

    def _send(self, msg: Incoming) -> None:
        if self._deliver is None:
            raise RuntimeError("PlannerLink used before start() or after close()")
        self._deliver(msg)

    def _header(self, stamp: datetime) -> Header:
        self._seq += 1
        return Header(sender=_SENDER, seq=self._seq, stamp=stamp)

    def _profile(self, truck: str, loaded: bool) -> VehicleProfile:
        prof = self._profiles.get((truck, loaded))
        if prof is None:
            prof = self._profiles[truck, loaded] = self.site.profile_for(truck, loaded=loaded)
        return prof

    def _cell(self, point: Point, field: str) -> Cell:
        if point.location is not None:
            return self.terrain.cell_of_location(point.location, field=field)
        if point.cell is not None:
            return self.terrain.check_cell(point.cell, field=field)
        assert point.x is not None and point.y is not None  # Point's validator
        return self.terrain.cell_of_world(point.x, point.y, field=field)

    def _route(self, task: HaulTask, truck: str, leg: str, start: Cell, goal: Cell,
               profile: VehicleProfile, stamp: datetime) -> Route:
        key = (start, goal, profile)
        cached = self._cache.get(key)
        update = {"header": self._header(stamp), "route_id": f"{task.task_id}.{leg}",
                  "task_id": task.task_id, "truck_id": truck, "leg": leg}
        if cached is not None:
            self.hits += 1
            # the template was validated when it was built; only ids and stamp differ
            return cached.model_copy(update={**update, "cache_hit": True})
        result = plan(self.terrain, start, goal, profile, self.options)
        self.plans += 1
        route = _route_of(result, **update)
        if self.cache_enabled:
            self._cache[key] = route
        return route


def _route_of(result: PlanResult, **ids: Any) -> Route:
    return Route(revision=1, terrain_version=result.terrain_version,
                 algorithm=result.algorithm, profile=result.profile, optimal=result.optimal,
                 waypoints=result.waypoints, length_m=result.length_m, cost=result.cost,
                 eta_s=result.eta_s, max_grade_pct=result.max_grade_pct,
                 nodes_expanded=result.nodes_expanded, plan_ms=result.plan_ms, **ids)
