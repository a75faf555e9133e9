"""The task book: haul tasks, their legs and the trucks, on the control thread only.

A task goes ``accepted`` -> ``planned`` -> ``assigned`` -> ``in_progress`` ->
``done`` (its load dumped: the truck's first idle state after the haul leg's
TripReport), or ``failed`` with an :class:`~dispatcher.protocol.Error`. Both
legs (the truck's position to the origin, empty; the haul, loaded) are
planned before either is published. A terrain update re-plans the legs it
touches (:meth:`TaskBook.replan_crossing`); a re-planned leg keeps its
``route_id`` with the next ``revision``.

This module holds the book's state and the flow of a task: taking it
(:meth:`TaskBook.on_task`), choosing its truck (:mod:`dispatcher.service.assign`
decides; :meth:`TaskBook.dispatch_pending` and :meth:`TaskBook.on_candidates`
carry it out) and planning its legs. The book's other jobs are mixins in
modules of their own, over the same state:

- :mod:`dispatcher.service.handover`: the other dispatchers, leases, claimed
  tasks, fencing and store failures;
- :mod:`dispatcher.service.reports`: what trucks report, and the deadlines;
- :mod:`dispatcher.service.outcomes`: how tasks end, refusals, and publishing;
- :mod:`dispatcher.service.console`: an operator's cancel, and the task and truck lists.

Mixins rather than collaborator objects: the parts share every record (a
lease round assigns a waiting task; a truck's report finishes one, or starts
one that waited for its lease) and call into each other both ways, so
collaborators would each hold the whole book anyway. One object keeps that
state in one place, keeps the handlers the dispatcher wires (``book.on_task``,
``book.on_leases``, ...) where they were, and each mixin declares what it uses
of the rest, which mypy checks against the real thing.

Task legs are looked up in the route cache before they are planned (a shift
repeats the same few legs), so a leg can be published without a search.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from dispatcher.errors import BadRequest, Conflict, Overloaded, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.points import cell_of_point
from dispatcher.pool import PlanOutcome
from dispatcher.protocol import Error, ErrorCode, HaulTask, Keys, check_id, decode
from dispatcher.protocol.route_body import planned_part, route_json
from dispatcher.route_cache import CacheKey, RouteCache
from dispatcher.service import assign, deadlines
from dispatcher.service.console import Console
from dispatcher.service.handover import Handover
from dispatcher.service.leases import LeaseKeeper
from dispatcher.service.outcomes import Outcomes
from dispatcher.service.peers import Peers
from dispatcher.service.planning import Headers, Planning
from dispatcher.service.records import LIVE, Leg, TaskRecord, TruckRecord, stored_leg
from dispatcher.service.reports import TruckReports
from dispatcher.service.terrain import TerrainVersions, crosses
from dispatcher.service.traffic import TrafficDesk
from dispatcher.store import Fenced, StoredTask, StoreError, TaskStore
from dispatcher.transport import Bus
from planner import Cell, Terrain

__all__ = ["TaskBook"]

log = logging.getLogger(__name__)

Post = Callable[[str, tuple[Any, ...]], None]
"""``post(kind, args)``: hand work to the control thread (from a pool thread)."""


class TaskBook(Handover, TruckReports, Outcomes, Console):
    """Tasks, legs and trucks of one dispatcher; every method runs on the control thread."""

    def __init__(self, *, dispatcher_id: str, bus: Bus, keys: Keys, planning: Planning,
                 terrains: TerrainVersions, cache: RouteCache, metrics: DispatcherMetrics,
                 headers: Headers, post: Post, store: TaskStore | None = None,
                 leases: LeaseKeeper | None = None, finished_kept: int = 1000,
                 truck_silence_s: float = 30.0, progress_s: float = 120.0) -> None:
        self.me = dispatcher_id
        self.bus = bus
        self.keys = keys
        self.planning = planning
        self.site = planning.site
        self.terrains = terrains
        self.cache = cache
        self.metrics = metrics
        self.headers = headers
        self.post = post
        self.store = store
        self.leases = leases
        self.finished_kept = finished_kept
        self.truck_silence_s = truck_silence_s
        self.progress_s = progress_s
        self._finished: deque[str] = deque()  # done or failed, oldest first (see _retire)
        self._tasks: dict[str, TaskRecord] = {}
        self._pending: list[str] = []  # tasks waiting for a free truck, oldest first
        self._trucks = {t.truck_id: TruckRecord(t.truck_id, t.start) for t in self.site.fleet}
        self.peers = Peers(dispatcher_id, self._trucks, leased=leases is not None)
        self._foreign_tasks: dict[str, str] = {}  # task id -> the other dispatcher holding it
        self._planning_legs: dict[CacheKey, list[Leg]] = {}  # legs waiting for one plan
        # truck -> a named task, accepted, planned once the truck is this one's and has reported
        self._waiting: dict[str, str] = {}
        self._take_up_later: set[str] = set()  # let go on a store failure (on_store_error)
        self.traffic = (TrafficDesk(self.site, self.site.traffic, bus=bus, keys=keys,
                                    headers=headers, metrics=metrics)
                        if self.site.traffic is not None else None)

    # -- what the metrics read --------------------------------------------------------------
    def trucks_alive(self) -> int:
        return sum(t.alive for t in list(self._trucks.values()))

    def tasks_active(self) -> int:
        return sum(r.status in ("accepted", *LIVE) for r in list(self._tasks.values()))

    def release_versions(self) -> None:
        """Let go of the older terrain versions that no live task's route names."""
        if len(self.terrains.held) > 1:
            self.terrains.release({leg.terrain_version for rec in self._tasks.values()
                                   if rec.status in LIVE for leg in rec.legs if leg.revision})

    # -- haul tasks -----------------------------------------------------------------------
    def on_task(self, key: str, payload: bytes) -> None:
        key_id = key.rsplit("/", 1)[-1]
        task: HaulTask | None = None
        problem: Exception | None = None
        try:
            task = decode(HaulTask, payload)
            if task.task_id != key_id:
                raise BadRequest(f"task_id {task.task_id!r} differs from the key's {key_id!r}",
                                 field="task_id")
        except (ValidationError, BadRequest, ValueError) as exc:
            task, problem = None, exc
        if key_id not in self._tasks:  # the dispatcher holding a task answers its repeats
            if not self.peers.handles_task(key_id, task.truck_id if task else None):
                return
            if self._foreign_tasks.get(key_id) in self.peers.members:
                return  # another alive dispatcher holds it (taken before a membership change)
        try:
            check_id(key_id, "task_id")
        except ValueError as exc:  # no status key can be built for it: count and drop
            self._count_error(to_error(BadRequest(str(exc), field="task_id")))
            log.info("task on key %s dropped: %s", key, exc)
            return
        if task is None:
            assert problem is not None
            self._refuse(key_id, to_error(problem))
            return
        known: TaskRecord | StoredTask | None = self._tasks.get(task.task_id)
        if known is None and self.store is not None:
            with self._writing(task.task_id):
                known = self.store.add_task(task, owner=self.me)  # None: new, and now stored
            if isinstance(known, StoredTask) and self._ours_to_take_up(known) \
                    and known.content == task.content_key():
                self._take_up(known)  # stored, never (or no longer) in hand: a write failed
                return
        if known is not None:  # a repeat: in memory, or finished before a restart
            if known.content == task.content_key():
                self.metrics.request("task", "repeat")
            else:
                self._refuse_conflict(task.task_id, known)
            self._republish(known)
            return
        rec = TaskRecord(task=task, content=task.content_key())
        self._tasks[task.task_id] = rec
        self.metrics.request("task", "accepted")
        self._publish_status(rec)
        try:
            terrain = self.terrains.current
            cell_of_point(terrain, task.origin, field="origin")
            cell_of_point(terrain, task.destination, field="destination")
            if task.truck_id is None:
                self._pending.append(task.task_id)
                self.dispatch_pending()
                return
            truck = self._trucks.get(task.truck_id)
            if truck is None:
                raise BadRequest(f"unknown truck {task.truck_id!r}; the fleet is "
                                 f"{', '.join(sorted(self._trucks))}", field="truck_id")
            busy = truck.task_id or truck.foreign_task
            if busy is not None or truck.offline:
                why = f"busy with task {busy}" if busy else "offline"
                raise Conflict(f"truck {truck.truck_id} is {why}", field="truck_id")
            if not self._owns_truck(truck.truck_id):  # its lease is on its way to this one
                truck.task_id = task.task_id
                self._waiting[truck.truck_id] = task.task_id
                return
            self._assign(rec, truck)
        except (StoreError, Fenced):
            raise  # the store's, not the task's: see on_store_error
        except Exception as exc:
            self._fail(rec, to_error(exc, context=f"task {task.task_id}"))

    def dispatch_pending(self) -> None:
        """Offer the next waiting task to every free truck: plan each one's way to the origin."""
        if not self._pending:
            return
        free = [t for t in self._trucks.values() if assign.is_free(t, self._owns_truck)]
        if not free:
            return
        task_id = assign.next_task(self._pending, {tid: self._tasks[tid].task.priority
                                                   for tid in self._pending})
        assert task_id is not None
        rec = self._tasks[task_id]
        try:
            self.planning.admit(len(free))
        except Overloaded as exc:
            self._fail(rec, to_error(exc))
            return
        terrain = self.terrains.current
        origin = cell_of_point(terrain, rec.task.origin, field="origin")
        options = self.planning.options()
        answers: dict[str, PlanOutcome] = {}
        lock = threading.Lock()

        def collect(truck_id: str) -> Callable[[PlanOutcome], None]:
            def done(outcome: PlanOutcome) -> None:  # on a pool thread
                with lock:
                    answers[truck_id] = outcome
                    complete = len(answers) == len(free)
                if complete:
                    self.post("candidates", (task_id, dict(answers)))
            return done

        rec.status = "accepted"
        for truck in free:
            truck.task_id = task_id  # reserved while candidates are planned
            self.planning.submit(terrain, self._truck_cell(truck), origin,
                                 self.site.profile_for(truck.truck_id, loaded=False), options,
                                 collect(truck.truck_id))

    def on_candidates(self, task_id: str, answers: dict[str, PlanOutcome]) -> None:
        for truck_id in answers:
            if self._trucks[truck_id].task_id == task_id:
                self._trucks[truck_id].task_id = None
        rec = self._tasks.get(task_id)
        if rec is None or rec.status != "accepted":  # cancelled while its candidates planned
            self.dispatch_pending()
            return
        etas: dict[str, float | Error] = {
            t: (o.result.planned_eta_s if o.result is not None else
                o.error or Error(code=ErrorCode.INTERNAL, message="no result"))
            for t, o in answers.items()}
        decision = assign.choose(
            etas, lambda t: assign.is_free(self._trucks[t], self._owns_truck))
        if isinstance(decision, assign.Retry):
            self._pending.insert(0, task_id)
        elif isinstance(decision, assign.Fail):
            self._fail(rec, decision.error)
        else:
            try:
                self._assign(rec, self._trucks[decision.truck_id])
            except (StoreError, Fenced):
                raise  # the store's, not the task's: see on_store_error
            except Exception as exc:  # e.g. overloaded: fail it, as the named-truck path does
                self._fail(rec, to_error(exc, context=f"task {task_id}"))
        self.dispatch_pending()

    def _assign(self, rec: TaskRecord, truck: TruckRecord) -> None:
        """Plan both legs for ``truck``: its position to the origin (empty), then the haul."""
        self.planning.admit(2)
        task = rec.task
        truck.task_id = task.task_id
        rec.truck_id = truck.truck_id
        terrain = self.terrains.current
        origin = cell_of_point(terrain, task.origin, field="origin")
        destination = cell_of_point(terrain, task.destination, field="destination")
        rec.legs = [
            Leg(f"{task.task_id}.to_origin", task.task_id, truck.truck_id, "to_origin", origin,
                 self.site.profile_for(truck.truck_id, loaded=False)),
            Leg(f"{task.task_id}.haul", task.task_id, truck.truck_id, "haul", destination,
                 self.site.profile_for(truck.truck_id, loaded=True)),
        ]
        for leg, start in zip(rec.legs, [self._truck_cell(truck), origin], strict=True):
            self._plan_leg(leg, start)

    # -- legs -----------------------------------------------------------------------------
    def _plan_leg(self, leg: Leg, start: Cell) -> None:
        """Plan ``leg`` from ``start`` on the current terrain.

        From the cache when it has the route; else by the pool, once for every
        leg that asks for the same route while it is being planned (a shift
        starts with many trucks sent the same way at once).
        """
        terrain = self.terrains.current
        leg.start = start
        key = RouteCache.key(terrain.version, start, leg.goal, leg.profile,
                             self.planning.options())
        cached = self.cache.lookup(key)
        if cached is not None:
            result, planned = cached
            self._leg_planned(leg, terrain, PlanOutcome(
                0, result, None, 0.0, 0.0, "cache",
                planned if planned is not None else planned_part(result)), cached=True)
            return
        waiting = self._planning_legs.get(key)
        if waiting is not None:
            waiting.append(leg)
            return
        self._planning_legs[key] = [leg]
        try:
            self.planning.submit(terrain, start, leg.goal, leg.profile, self.planning.options(),
                                 lambda outcome: self.post("planned", (key, terrain, outcome)))
        except BaseException:
            del self._planning_legs[key]
            raise

    def on_planned(self, key: CacheKey, terrain: Terrain, outcome: PlanOutcome) -> None:
        """A leg's route came from the pool: for every leg that waited for it."""
        legs = self._planning_legs.pop(key, [])
        if outcome.result is not None and outcome.planned_json is not None:
            r = outcome.result
            self.metrics.plan_done(r.plan_ms, r.nodes_expanded, r.method, r.gap_pct)
            self.cache.put(key, outcome.result, outcome.planned_json)
        for i, leg in enumerate(legs):
            self._leg_planned(leg, terrain, outcome, cached=i > 0)

    def _leg_planned(self, leg: Leg, terrain: Terrain, outcome: PlanOutcome,
                     cached: bool) -> None:
        rec = self._tasks.get(leg.task_id)
        if rec is None or rec.status in ("failed", "done") or rec.truck_id != leg.truck_id:
            return
        if terrain.version != self.terrains.current.version and leg.start is not None:
            self._plan_leg(leg, leg.start)  # planned on a version replaced meanwhile: again
            return
        result = outcome.result
        if outcome.error is not None or result is None or outcome.planned_json is None:
            self._fail(rec, outcome.error or Error(code=ErrorCode.INTERNAL, message="no result"))
            return
        leg.revision += 1
        leg.eta_s, leg.terrain_version = result.planned_eta_s, terrain.version
        leg.cells = result.cells
        sender, seq, stamp = self.headers.next_fields()
        leg.message = route_json(
            sender=sender, seq=seq, stamp=stamp, route_id=leg.route_id, revision=leg.revision,
            task_id=leg.task_id, truck_id=leg.truck_id, leg=leg.leg,
            terrain_version=terrain.version, planned=outcome.planned_json, cache_hit=cached,
            epoch=rec.epoch if self.leases is not None else None)
        if self.store is not None:
            with self._writing(leg.task_id):
                self.store.put_leg(leg.task_id, stored_leg(leg), fence=self._fence(rec))
        self.terrains.hold(terrain)
        if leg.revision > 1:
            self._publish_route(leg)
        elif all(each.revision for each in rec.legs):  # both first plans: publish the task
            rec.status = "planned"
            rec.eta_s = sum(each.eta_s for each in rec.legs)
            self._publish_status(rec)
            for each in rec.legs:
                self._publish_route(each)
            rec.status = "assigned"
            rec.progress = deadlines.Progress(at=time.monotonic())
            self._publish_status(rec)
        self.release_versions()

    def replan_crossing(self, touched: NDArray[np.bool_]) -> list[str]:
        """Plan again every unfinished leg whose route passes a ``touched`` cell; return the
        trucks of those legs, by id."""
        trucks: set[str] = set()
        for rec in self._tasks.values():
            if rec.status not in LIVE or rec.truck_id is None:
                continue
            truck = self._trucks[rec.truck_id]
            for i, leg in enumerate(rec.legs):
                if leg.done or not leg.cells or not crosses(leg.cells, touched):
                    continue
                on_it = truck.state is not None and truck.state.route_id == leg.route_id
                start = self._truck_cell(truck) if on_it or i == 0 else rec.legs[i - 1].goal
                self._plan_leg(leg, start)
                trucks.add(truck.truck_id)
        return sorted(trucks)

    def _truck_cell(self, truck: TruckRecord) -> Cell:
        terrain = self.terrains.current
        if truck.state is not None:
            return terrain.cell_of_world(truck.state.x, truck.state.y, field="truck")
        return terrain.cell_of_location(truck.start, field="truck")
