"""The task book: haul tasks, their legs and the trucks, on the control thread only.

A task goes ``accepted`` -> ``planned`` -> ``assigned`` -> ``in_progress`` ->
``done`` (its load dumped: the truck's first idle state after the haul leg's
TripReport), or ``failed`` with an :class:`~dispatcher.protocol.Error`. Both
legs (the truck's position to the origin, empty; the haul, loaded) are
planned before either is published. A terrain update re-plans the legs it
touches (:meth:`TaskBook.replan_crossing`); a re-planned leg keeps its
``route_id`` with the next ``revision``.

Who handles what with several dispatchers is :mod:`dispatcher.service.ownership`
(kept up to date in :mod:`dispatcher.service.peers`: with a store, through the
leases of :mod:`dispatcher.service.leases`); which truck gets an unnamed task
is :mod:`dispatcher.service.assign`. Both are pure; this module carries their
decisions out. With a store every write for a task is fenced
(:class:`~dispatcher.store.Fence`): a task another dispatcher has claimed, or a
truck whose lease this one has lost, raises :class:`~dispatcher.store.Fenced`
before anything is published, and :meth:`TaskBook.on_fenced` lets the task go.

Task legs are looked up in the route cache before they are planned (a shift
repeats the same few legs), so a leg can be published without a search.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from dispatcher.errors import BadRequest, Conflict, Overloaded, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import PlanOutcome
from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Keys,
    Route,
    TaskState,
    TaskStatus,
    TripReport,
    TruckState,
    check_id,
    decode,
    encode,
)
from dispatcher.protocol.route_body import planned_part, route_json
from dispatcher.route_cache import CacheKey, RouteCache
from dispatcher.service import assign, deadlines
from dispatcher.service.leases import LeaseKeeper, LeaseView
from dispatcher.service.peers import Peers
from dispatcher.service.planning import Headers, Planning
from dispatcher.service.points import cell_of_point
from dispatcher.service.records import Leg, TaskRecord, TruckRecord, resumed_task, stored_leg
from dispatcher.service.terrain import TerrainVersions, crosses
from dispatcher.store import Fence, Fenced, StoredTask, StoreError, TaskStore
from dispatcher.transport import Bus
from planner import Cell, Terrain

__all__ = ["TaskBook"]

log = logging.getLogger(__name__)

Post = Callable[[str, tuple[Any, ...]], None]
"""``post(kind, args)``: hand work to the control thread (from a pool thread)."""

_LIVE: tuple[TaskState, ...] = ("planned", "assigned", "in_progress")
_FOREIGN_KEPT = 100_000
"""Other dispatchers' tasks remembered at most (bounded: they come off the bus). A repeat
of one forgotten here is handled by whoever owns its id now (a shared store will tell)."""


class TaskBook:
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

    # -- what the metrics read --------------------------------------------------------------
    def trucks_alive(self) -> int:
        return sum(t.alive for t in list(self._trucks.values()))

    def tasks_active(self) -> int:
        return sum(r.status in ("accepted", *_LIVE) for r in list(self._tasks.values()))

    def release_versions(self) -> None:
        """Let go of the older terrain versions that no live task's route names."""
        if len(self.terrains.held) > 1:
            self.terrains.release({leg.terrain_version for rec in self._tasks.values()
                                   if rec.status in _LIVE for leg in rec.legs if leg.revision})

    # -- ownership ------------------------------------------------------------------------
    def _owns_truck(self, truck_id: str) -> bool:
        return self.peers.owns_truck(truck_id)

    def answers_unknown(self, key_id: str) -> bool:
        """Whether this dispatcher is the one to say a task id is unknown (any thread)."""
        return self.peers.handles_task(key_id, None)

    def _fence(self, rec: TaskRecord) -> Fence | None:
        """The fence of every store write for ``rec`` (None without leases)."""
        return Fence(self.me, rec.epoch, rec.truck_id) if self.leases is not None else None

    def on_leases(self, view: LeaseView) -> None:
        """A lease round's outcome: let go of lost trucks, take up claimed tasks, give up
        the free trucks another member prefers.

        After a (re)join, every open task held before is let go first (another
        dispatcher may have claimed it meanwhile); the claimed tasks are then
        this one's again, at their new epochs. A claimed task with both legs
        published has its truck again; its status and routes go out once more
        when the truck's token is seen (same route ids and revisions: a truck
        that has them ignores them). A named task not yet planned is planned
        once its truck is this one's and has reported where it is; an unnamed
        one waits for a free truck.
        """
        lost = self.peers.on_view(view)
        for rec in list(self._tasks.values()):
            if rec.status in ("accepted", *_LIVE) and (
                    view.joined or (rec.truck_id or rec.task.truck_id) in lost):
                self._let_go(rec, "its truck's lease is lost" if not view.joined
                             else "this dispatcher joined again")
        for stored in view.claimed:
            self._adopt(stored)
        busy = {t.truck_id for t in self._trucks.values()
                if t.task_id or t.foreign_task} | set(self._waiting)
        given = self.peers.give(busy)
        if given and self.leases is not None:
            log.info("trucks %s given up to the dispatchers that prefer them", sorted(given))
            self.leases.give_up(given)
        for truck_id in list(self._waiting):
            self._start_waiting(self._trucks[truck_id])
        self.dispatch_pending()

    def _adopt(self, stored: StoredTask) -> None:
        """Take up a task claimed in the store, as it was last written (see on_leases)."""
        known = self._tasks.get(stored.task.task_id)
        if known is not None and known.status not in ("done", "failed"):
            known.epoch = stored.epoch  # already held (a named task waiting for its lease)
            return
        rec = resumed_task(stored, lambda t, loaded: self.site.profile_for(t, loaded=loaded))
        task_id = rec.task.task_id
        self._tasks[task_id] = rec
        truck = self._trucks.get(rec.truck_id or rec.task.truck_id or "")
        if rec.status in _LIVE and truck is not None and rec.legs \
                and all(leg.revision for leg in rec.legs):
            truck.task_id = task_id  # its status and routes go out when the truck is seen
            rec.status = "assigned" if rec.status == "planned" else rec.status
            for leg in rec.legs:
                self._reissue(leg, rec.epoch)
            if truck.alive:
                self._send_again(truck)
        elif rec.task.truck_id is None or truck is None:
            rec.status, rec.truck_id, rec.legs = "accepted", None, []
            self._pending.append(task_id)
        else:
            rec.status, rec.truck_id, rec.legs = "accepted", None, []
            truck.task_id = task_id  # reserved: planned once the truck is ours and reports
            self._waiting[truck.truck_id] = task_id
        log.info("task %s taken up (%s, truck %s, epoch %d)", task_id, rec.status,
                 rec.truck_id or rec.task.truck_id or "none yet", rec.epoch)

    def _reissue(self, leg: Leg, epoch: int) -> None:
        """The leg's route as this dispatcher sends it now: the same route and revision
        under a new header and the task's new epoch."""
        route = decode(Route, leg.message)
        sender, seq, stamp = self.headers.next_fields()
        leg.message = route_json(
            sender=sender, seq=seq, stamp=stamp, route_id=leg.route_id, revision=leg.revision,
            task_id=leg.task_id, truck_id=leg.truck_id, leg=leg.leg,
            terrain_version=leg.terrain_version, planned=planned_part(route),
            cache_hit=route.cache_hit, epoch=epoch if self.leases is not None else None)

    def _let_go(self, rec: TaskRecord, why: str) -> None:
        """Forget an open task without publishing anything: it is another's now."""
        log.warning("task %s let go: %s", rec.task.task_id, why)
        self._release_truck(rec)
        truck = self._trucks.get(rec.task.truck_id or "")
        if truck is not None and self._waiting.get(truck.truck_id) == rec.task.task_id:
            del self._waiting[truck.truck_id]
            if truck.task_id == rec.task.task_id:
                truck.task_id = None
        if rec.task.task_id in self._pending:
            self._pending.remove(rec.task.task_id)
        del self._tasks[rec.task.task_id]

    def on_fenced(self, exc: Fenced) -> None:
        """A store write was refused (the task was claimed, or a truck's lease lost)."""
        rec = self._tasks.get(exc.task_id)
        self.metrics.request("task", "fenced")
        if rec is not None:
            self._let_go(rec, str(exc))
        if self.leases is not None:
            self.leases.wake()

    @contextmanager
    def _writing(self, task_id: str) -> Iterator[None]:
        """A store write for ``task_id``: a StoreError raised in it names the task."""
        try:
            yield
        except StoreError as exc:
            exc.task_id = task_id
            raise

    def on_store_error(self, exc: StoreError) -> None:
        """A store write failed (the database down, restarting): the task it was for is
        let go from memory and taken up again from the store once it answers (on_tick),
        so a passing outage neither fails a task nor strands it."""
        task_id = exc.task_id
        if task_id is None:
            return
        rec = self._tasks.get(task_id)
        if rec is not None and rec.status not in ("done", "failed"):
            self._let_go(rec, f"the store failed: {exc}")
        self._take_up_later.add(task_id)

    def _ours_to_take_up(self, stored: StoredTask) -> bool:
        """An open stored task this dispatcher may take up but does not hold."""
        open_ = stored.status is None or stored.status.status not in ("done", "failed")
        return (open_ and stored.task.task_id not in self._tasks
                and stored.owner in (self.me, None) and self.store is not None)

    def _take_up(self, stored: StoredTask) -> None:
        self._adopt(stored)
        truck = self._trucks.get(stored.task.truck_id or "")
        if truck is not None:
            self._start_waiting(truck)
        self.dispatch_pending()

    def _take_up_again(self) -> None:
        """The tasks let go on a store failure, from the store (on_tick; bounded by them)."""
        assert self.store is not None
        for task_id in sorted(self._take_up_later):
            stored = self.store.task(task_id)  # a StoreError: still down, next tick
            self._take_up_later.discard(task_id)
            if stored is not None and self._ours_to_take_up(stored):
                log.info("task %s taken up again after a store failure", task_id)
                self._take_up(stored)

    def _start_waiting(self, truck: TruckRecord) -> None:
        """Plan the named task waiting for ``truck`` once the truck is ours and has reported."""
        task_id = self._waiting.get(truck.truck_id)
        if task_id is None or not self._owns_truck(truck.truck_id) or truck.state is None:
            return
        del self._waiting[truck.truck_id]
        rec = self._tasks.get(task_id)
        if rec is None or rec.status != "accepted":
            return
        try:
            self._assign(rec, truck)
        except (StoreError, Fenced):
            raise  # the store's, not the task's: see on_store_error
        except Exception as exc:
            self._fail(rec, to_error(exc, context=f"task {task_id}"))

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
        rec = self._tasks[task_id]  # accepted, so still in memory
        for truck_id in answers:
            if self._trucks[truck_id].task_id == task_id:
                self._trucks[truck_id].task_id = None
        etas: dict[str, float | Error] = {
            t: (o.result.eta_s if o.result is not None else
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
            self.metrics.plan_done(outcome.result.plan_ms, outcome.result.nodes_expanded)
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
        leg.eta_s, leg.terrain_version = result.eta_s, terrain.version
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

    def replan_crossing(self, touched: NDArray[np.bool_]) -> None:
        """Plan again every unfinished leg whose route passes a ``touched`` cell."""
        for rec in self._tasks.values():
            if rec.status not in _LIVE or rec.truck_id is None:
                continue
            truck = self._trucks[rec.truck_id]
            for i, leg in enumerate(rec.legs):
                if leg.done or not leg.cells or not crosses(leg.cells, touched):
                    continue
                on_it = truck.state is not None and truck.state.route_id == leg.route_id
                start = self._truck_cell(truck) if on_it or i == 0 else rec.legs[i - 1].goal
                self._plan_leg(leg, start)

    # -- what trucks report ----------------------------------------------------------------
    def on_state(self, key: str, payload: bytes) -> None:
        state = decode(TruckState, payload)
        truck = self._trucks.get(state.truck_id)
        if truck is None:
            self.metrics.request("state", "unknown_truck")
            return
        # a position off the map would make every plan from this truck fail: refuse it here
        self.terrains.current.cell_of_world(state.x, state.y, field="truck_state")
        was_new = truck.state is None
        truck.state = state
        if truck.stuck_at is not None and deadlines.moved(truck.stuck_at, state):
            truck.stuck_at, was_new = None, True  # it moves again: free for work
        freed = self._note_foreign_state(truck, state)
        rec = self._tasks.get(state.task_id) if state.task_id else None
        if (rec is not None and rec.status == "assigned" and rec.truck_id == state.truck_id
                and state.status != "idle"):
            rec.status = "in_progress"
            self._publish_status(rec)
        if rec is not None and rec.truck_id == state.truck_id and state.loaded:
            rec.loaded_seen = True  # it has its load: once empty and idle again, it dumped
        mine = self._tasks.get(truck.task_id) if truck.task_id else None
        if mine is not None and mine.progress is not None and mine.truck_id == truck.truck_id:
            mine.progress.seen(state, time.monotonic())
        if truck.truck_id in self._waiting:
            self._start_waiting(truck)
            return
        if mine is not None and state.done_with(mine.task.task_id) and (
                _past_the_load(mine) or state.last_task == mine.task.task_id):
            self._finish(mine)
        elif was_new or freed:
            self.dispatch_pending()

    def on_trip(self, key: str, payload: bytes) -> None:
        trip = decode(TripReport, payload)
        rec = self._tasks.get(trip.task_id) if trip.task_id else None
        if rec is None or rec.truck_id != trip.truck_id:
            self.metrics.request("trip", "unknown_task")
            return
        for leg in rec.legs:
            if leg.route_id == trip.route_id and not leg.done:
                leg.done = True
                if self.store is not None:
                    with self._writing(rec.task.task_id):
                        self.store.leg_done(leg.route_id, fence=self._fence(rec))
        if trip.leg == "haul" and rec.status not in ("failed", "done"):
            rec.hauled = True  # at the dump: done once the truck reports it has dumped
            truck = self._trucks[trip.truck_id]
            if truck.state is not None and truck.state.header.seq > trip.header.seq \
                    and truck.state.done_with(rec.task.task_id):
                self._finish(rec)  # the idle report overtook the trip report

    def on_truck_alive(self, key: str, alive: bool) -> None:
        truck = self._trucks.get(key.rsplit("/", 1)[-1])
        if truck is None:
            return
        truck.alive = alive
        truck.was_alive |= alive
        truck.offline_since = None if alive else time.monotonic()
        if alive:
            self._send_again(truck)
            self.dispatch_pending()
        else:
            log.info("truck %s offline", truck.truck_id)

    def on_tick(self, now: float) -> None:
        """Once a second: the deadlines of :mod:`dispatcher.service.deadlines`.

        A task whose truck has been silent ``truck_silence_s``, or online but
        getting nowhere for ``progress_s`` twice (its leg planned again from the
        truck in between), is taken off the truck: an unnamed one goes back to
        the queue, first in line, for another truck (whose routes carry the same
        route ids, from revision 1, on its own route key); a named one fails
        (``unavailable`` or ``timeout``), its truck named in the reason.
        """
        if self._take_up_later:
            self._take_up_again()
        for truck in self._trucks.values():
            rec = self._tasks.get(truck.task_id) if truck.task_id else None
            if rec is None or rec.status not in _LIVE:
                continue
            if rec.progress is None:  # taken up after a restart or a takeover: from now
                rec.progress = deadlines.Progress(at=now)
            what = deadlines.verdict(rec.progress, offline_since=truck.offline_since, now=now,
                                     silence_s=self.truck_silence_s, progress_s=self.progress_s)
            if what == "replan":
                leg = next((leg for leg in rec.legs if not leg.done), None)
                if leg is not None:
                    log.info("task %s: truck %s has got nowhere for %.0f s; leg %s planned "
                             "again from it", rec.task.task_id, truck.truck_id,
                             now - rec.progress.at, leg.route_id)
                    self._plan_leg(leg, self._truck_cell(truck))
                rec.progress.replanned, rec.progress.at = True, now
            elif what != "ok":
                why, code = ((f"truck {truck.truck_id} has been offline for "
                              f"{now - (truck.offline_since or now):.0f} s", ErrorCode.UNAVAILABLE)
                             if what == "off_silent" else
                             (f"truck {truck.truck_id} has got nowhere for "
                              f"{now - rec.progress.at:.0f} s, its route sent again",
                              ErrorCode.TIMEOUT))
                if what == "off_stuck" and truck.state is not None:  # no work till it moves
                    truck.stuck_at = (truck.state.x, truck.state.y, truck.state.status)
                self._take_off(rec, Error(code=code, message=why, field="truck_id"))
        self.dispatch_pending()

    def _take_off(self, rec: TaskRecord, error: Error) -> None:
        """Take a task off its truck: a named one fails; an unnamed one is queued again."""
        if rec.task.truck_id is not None:
            self._fail(rec, error)
            return
        log.info("task %s taken off its truck: %s", rec.task.task_id, error.message)
        self._release_truck(rec)
        rec.status, rec.truck_id, rec.eta_s, rec.loaded_seen = "accepted", None, None, False
        rec.legs, rec.hauled, rec.progress = [], False, None
        self._publish_status(rec)
        self._pending.insert(0, rec.task.task_id)

    def _send_again(self, truck: TruckRecord) -> None:
        """A truck (re)appeared: its task's status and routes once more, in case it missed
        them (a restart of this dispatcher, a cut of the truck's link)."""
        rec = self._tasks.get(truck.task_id) if truck.task_id else None
        if rec is None or rec.status not in ("assigned", "in_progress") \
                or not all(leg.revision for leg in rec.legs):
            return
        self._publish_status(rec)
        for leg in rec.legs:
            if not leg.done:
                self._publish_route(leg)

    # -- other dispatchers ------------------------------------------------------------------
    def on_status(self, key: str, payload: bytes) -> None:
        """Another dispatcher's task status: which truck it gave a task, and when that ended."""
        if self.keys.chunk(key, 1) in self._tasks:  # one of ours (the key names the task)
            return
        try:
            status = decode(TaskStatus, payload)
        except ValidationError:  # not ours to refuse: whoever sent it is no dispatcher
            log.debug("task status on %s ignored: not a TaskStatus", key)
            return
        if status.header.sender == self.me or status.task_id in self._tasks:
            return
        if status.status != "failed" or status.truck_id is not None:  # not a refused message
            self._foreign_tasks.setdefault(status.task_id, status.header.sender)
            if len(self._foreign_tasks) > _FOREIGN_KEPT:  # bounded: the oldest goes first
                del self._foreign_tasks[next(iter(self._foreign_tasks))]
        truck = self._trucks.get(status.truck_id or "")
        if truck is None:
            return
        if status.status in ("assigned", "in_progress"):
            if truck.foreign_task != status.task_id:
                truck.foreign_task, truck.foreign_started = status.task_id, False
        elif status.status in ("done", "failed") and truck.foreign_task == status.task_id:
            truck.foreign_task, truck.foreign_started = None, False
            self.dispatch_pending()

    def on_dispatcher_alive(self, key: str, alive: bool) -> None:
        """A dispatcher's token came or went. With leases this goes to the lease keeper
        (the lease decides; see :mod:`dispatcher.service.leases`); without, the trucks
        are shared out again at once."""
        other = key.rsplit("/", 1)[-1]
        if not self.peers.on_alive(other, alive):
            return
        if self.leases is not None:
            if other != self.me:
                self.leases.note_alive(other, alive)
            return
        log.info("dispatchers alive: %s; this one owns %d trucks",
                 ", ".join(sorted(self.peers.alive)), sum(map(self._owns_truck, self._trucks)))
        # tell a newcomer (or a new owner) which trucks this one keeps busy
        for rec in self._tasks.values():
            if rec.status in ("assigned", "in_progress"):
                self._publish_status(rec)
        self.dispatch_pending()  # trucks it has just taken over may be free

    def _note_foreign_state(self, truck: TruckRecord, state: TruckState) -> bool:
        """Track a task another dispatcher gave ``truck`` from its state; True once it ended."""
        if state.task_id is not None and state.task_id not in self._tasks:
            truck.foreign_task, truck.foreign_started = state.task_id, True
            return False
        if truck.foreign_task is not None and truck.foreign_started \
                and state.done_with(truck.foreign_task):
            truck.foreign_task, truck.foreign_started = None, False
            return True
        return False

    # -- outcomes -------------------------------------------------------------------------
    def _finish(self, rec: TaskRecord) -> None:
        """The task's load is dumped: ``done``, and its truck is free."""
        rec.status = "done"
        self._release_truck(rec)
        self._publish_status(rec)
        self._retire(rec)
        self.release_versions()
        self.dispatch_pending()

    def _fail(self, rec: TaskRecord, error: Error) -> None:
        rec.status, rec.error = "failed", error
        self._count_error(error)
        self._release_truck(rec)
        self._publish_status(rec)
        self._retire(rec)
        log.info("task %s failed: %s %s", rec.task.task_id, error.code.value, error.message)

    def _retire(self, rec: TaskRecord) -> None:
        """Keep the newest ``finished_kept`` finished tasks in memory; older ones leave it.

        With a store they stay answerable (a repeat, a status query read it
        there); without one, a repeat of a task that left memory is a new task.
        """
        self._finished.append(rec.task.task_id)
        while len(self._finished) > self.finished_kept:
            old = self._tasks.get(self._finished.popleft())
            if old is not None and old.status in ("done", "failed"):
                del self._tasks[old.task.task_id]

    def _refuse_conflict(self, task_id: str, known: TaskRecord | StoredTask) -> None:
        """A repeat with other content: refused on the task's ``refused`` key; the original's
        status key is left alone."""
        state = known.status if isinstance(known, TaskRecord) else (
            known.status.status if known.status is not None else "accepted")
        error = to_error(Conflict(f"task {task_id!r} exists with different content; the "
                                  f"original stands (status {state})", field="task_id"))
        self._count_error(error)
        self.bus.put(self.keys.task_refused(task_id), encode(TaskStatus(
            header=self.headers.next(), task_id=task_id, status="failed", error=error)))

    def _republish(self, known: TaskRecord | StoredTask) -> None:
        """Publish a known task's latest status again (for a repeat), with a new header; a
        task under way, its routes not yet driven too (the sender may have missed them: a
        put during a cut is lost; a truck that has them ignores them)."""
        truck = self._trucks.get(known.truck_id or "") if isinstance(known, TaskRecord) else None
        if isinstance(known, TaskRecord) and truck is not None and truck.task_id == \
                known.task.task_id and known.status in ("assigned", "in_progress"):
            self._send_again(truck)
        elif isinstance(known, TaskRecord):
            self._publish_status(known)
        elif known.status is not None:
            self.bus.put(self.keys.task_status(known.task.task_id), encode(
                known.status.model_copy(update={"header": self.headers.next()})))

    def status_of(self, task_id: str) -> TaskStatus | None:
        """The latest status of a task this dispatcher holds or stored; any thread may ask."""
        rec = self._tasks.get(task_id)
        if rec is not None and rec.last_status is not None:
            return rec.last_status
        stored = self.store.task(task_id) if self.store is not None else None
        return stored.status if stored is not None else None

    def _refuse(self, task_id: str, error: Error) -> None:
        """A failed status for a task message that was not taken (no task record)."""
        self._count_error(error)
        self.bus.put(self.keys.task_status(task_id), encode(TaskStatus(
            header=self.headers.next(), task_id=task_id, status="failed", error=error)))

    def _release_truck(self, rec: TaskRecord) -> None:
        truck = self._trucks.get(rec.truck_id) if rec.truck_id is not None else None
        if truck is not None and truck.task_id == rec.task.task_id:
            truck.task_id = None

    def _count_error(self, error: Error) -> None:
        self.metrics.request("task", error.code.value)
        self.metrics.error(error.code.value)

    def _publish_status(self, rec: TaskRecord) -> None:
        status = TaskStatus(header=self.headers.next(), task_id=rec.task.task_id,
                            status=rec.status, truck_id=rec.truck_id,
                            route_ids=tuple(leg.route_id for leg in rec.legs if leg.revision),
                            eta_s=rec.eta_s, error=rec.error,
                            epoch=rec.epoch if self.leases is not None else None)
        if self.store is not None:  # written before it is published
            with self._writing(rec.task.task_id):
                self.store.record_status(status, fence=self._fence(rec))
        rec.last_status = status
        self.bus.put(self.keys.task_status(rec.task.task_id), encode(status))

    def _publish_route(self, leg: Leg) -> None:
        self.bus.put(self.keys.truck_route(leg.truck_id), leg.message)
        self.metrics.route_published()
        log.info("route %s rev %d -> %s (task %s, terrain %s)", leg.route_id, leg.revision,
                 leg.truck_id, leg.task_id, leg.terrain_version)

    def _truck_cell(self, truck: TruckRecord) -> Cell:
        terrain = self.terrains.current
        if truck.state is not None:
            return terrain.cell_of_world(truck.state.x, truck.state.y, field="truck")
        return terrain.cell_of_location(truck.start, field="truck")


def _past_the_load(rec: TaskRecord) -> bool:
    """Whether the task's truck has its load (or has dumped it): its haul was reported
    driven, it was seen loaded, or its way to the origin was driven (what follows is
    loading, never idle). Then the truck's own report that it is idle, empty and free
    means the load is dumped, even when the haul's TripReport was lost (a cut, a
    restart of this dispatcher: the legs' trips are stored)."""
    return rec.hauled or rec.loaded_seen or any(
        leg.leg == "to_origin" and leg.done for leg in rec.legs)

