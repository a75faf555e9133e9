"""The dispatch service: route requests, haul tasks, trucks and terrain updates over a Bus.

Threads (docs/DISPATCHER.md):

- a route request is handled on the transport's own thread (a ``direct``
  queryable): decoded, resolved, answered from the cache or refused there, or
  handed to the planner pool;
- the bus delivery thread calls the other ``_on_*`` handlers, which post to
  the control inbox;
- the control thread owns tasks, trucks, routes and terrain versions, and
  is the one place that publishes routes and task statuses;
- the pool's result thread runs the job callbacks: a route request's reply,
  or a post to the control inbox;
- the metrics thread publishes :class:`~dispatcher.protocol.Metrics` each
  ``metrics_interval_s``.

Nothing here imports Zenoh: the service is tested over an in-memory bus.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from dispatcher.errors import BadRequest, Conflict, Overloaded, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome
from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    Route,
    RouteRequest,
    TaskState,
    TaskStatus,
    TerrainUpdate,
    TripReport,
    TruckState,
    check_id,
    decode,
    encode,
)
from dispatcher.protocol.route_body import route_reply, route_tail
from dispatcher.route_cache import RouteCache
from dispatcher.service.points import cell_of_point
from dispatcher.site import Site
from dispatcher.terrain_edit import apply_update
from dispatcher.transport import Bus, Closeable, Query
from planner import Cell, PlanOptions, PlanResult, Terrain, VehicleProfile
from planner.errors import PlannerError

__all__ = ["Dispatcher"]

log = logging.getLogger(__name__)


def utc_now() -> datetime:
    return datetime.now(UTC)


@dataclass
class _Leg:
    """One route the dispatcher owns (a task leg), kept to re-plan it on terrain changes."""

    route_id: str
    task_id: str
    truck_id: str
    leg: str
    goal: Cell
    profile: VehicleProfile
    route: Route | None = None
    cells: NDArray[np.int64] | None = None
    done: bool = False
    start: Cell | None = None  # where its latest plan started


@dataclass
class _Task:
    task: HaulTask
    content: str
    status: TaskState = "accepted"
    truck_id: str | None = None
    legs: list[_Leg] = field(default_factory=list)
    error: Error | None = None
    eta_s: float | None = None
    hauled: bool = False  # the haul leg's TripReport came: done once the truck is idle again


@dataclass
class _Truck:
    truck_id: str
    start: str
    alive: bool = False
    was_alive: bool = False
    state: TruckState | None = None
    task_id: str | None = None  # a task of this dispatcher (or a candidate reservation)
    # a task another dispatcher gave it (seen in its statuses or in the truck's own state);
    # ``foreign_started``: the truck has reported working on it, so an idle report ends it
    foreign_task: str | None = None
    foreign_started: bool = False

    @property
    def offline(self) -> bool:
        """Seen alive once, and its token has gone since."""
        return self.was_alive and not self.alive


class Dispatcher:
    """The dispatch service over a :class:`~dispatcher.transport.Bus` and a planner pool.

    Parameters
    ----------
    site
        Terrain, vehicle profiles, fleet and planner defaults.
    bus, pool, cache, metrics
        Collaborators, owned by the caller (the caller closes the bus and pool).
    keys, dispatcher_id
        Key layout and this dispatcher's id (also its liveliness token).
    queue_bound
        Planning jobs in flight at most; past it a request gets ``overloaded``.
    max_expansions_cap, plan_timeout_s
        Server limits: a request's budget is clamped to them. A request that
        names no ``max_expansions`` gets the site's
        :meth:`~dispatcher.site.PlannerDefaults.expansion_budget` (then clamped).
    clock
        UTC clock for headers (injected for tests).
    """

    def __init__(self, site: Site, bus: Bus, pool: PlannerPool, *, keys: Keys,
                 dispatcher_id: str, cache: RouteCache, metrics: DispatcherMetrics,
                 queue_bound: int = 256, max_expansions_cap: int | None = None,
                 plan_timeout_s: float = 2.0, metrics_interval_s: float = 1.0,
                 clock: Callable[[], datetime] = utc_now) -> None:
        self.site = site
        self.bus = bus
        self.pool = pool
        self.keys = keys
        self.dispatcher_id = dispatcher_id
        self.cache = cache
        self.metrics = metrics
        self.queue_bound = queue_bound
        self.max_expansions_cap = max_expansions_cap
        self.default_budget = site.planner.expansion_budget(site.terrain.shape)
        self.plan_timeout_s = plan_timeout_s
        self.metrics_interval_s = metrics_interval_s
        self.clock = clock
        self.terrain: Terrain = site.terrain  # swapped by the control thread only
        self._versions: dict[str, Terrain] = {site.terrain.version: site.terrain}
        self._seq = itertools.count()
        self._seq_lock = threading.Lock()
        self._job_ids = itertools.count(1)
        self._options_memo: dict[tuple[Any, ...], PlanOptions] = {}
        self._inbox: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._tasks: dict[str, _Task] = {}
        self._pending: list[str] = []  # tasks waiting for a free truck, oldest first
        self._trucks = {t.truck_id: _Truck(t.truck_id, t.start) for t in site.fleet}
        self._dispatchers: set[str] = {dispatcher_id}
        self._foreign_tasks: dict[str, str] = {}  # task id -> the other dispatcher holding it
        self._handles: list[Closeable] = []
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = time.monotonic()

    # -- lifecycle ---------------------------------------------------------------
    def start(self) -> None:
        """Declare everything on the bus and start the control and metrics threads."""
        k = self.keys
        self._threads = [threading.Thread(target=self._control_loop, name="dispatch-control",
                                          daemon=True),
                         threading.Thread(target=self._metrics_loop, name="dispatch-metrics",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        self._handles += [
            self.bus.watch_alive(k.alive_dispatchers_all(), self._on_dispatcher_alive),
            self.bus.watch_alive(k.alive_trucks_all(), self._on_truck_alive),
            self.bus.subscribe(k.tasks_all(), self._on_task),
            self.bus.subscribe(k.truck_states_all(), self._on_truck_state),
            self.bus.subscribe(k.truck_trips_all(), self._on_trip),
            self.bus.subscribe(k.terrain_updates(), self._on_terrain_update),
            self.bus.subscribe(k.task_status_all(), self._on_status),
            self.bus.queryable(k.plan(), self._on_plan_query, direct=True),
            self.bus.token(k.alive_dispatcher(self.dispatcher_id)),
        ]
        log.info("dispatcher %s serving site %s (terrain %s) on %s", self.dispatcher_id,
                 self.site.name, self.terrain.version, k.root)

    def close_intake(self) -> None:
        """Withdraw the token, then stop taking requests and messages (idempotent)."""
        for h in reversed(self._handles):  # the token was declared last: it goes first
            h.close()
        self._handles.clear()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop intake, answer what is in flight, stop the threads.

        Planning jobs already accepted are waited for (at most ``timeout_s``).
        A pool reports a job done just before its callback runs, so an owner
        that wants every callback handled calls :meth:`close_intake`, closes
        the pool (which waits for its callbacks) and then calls ``stop``.
        """
        if self._stopping.is_set():
            return
        self.close_intake()
        deadline = time.monotonic() + timeout_s
        while self.pool.in_flight() > 0 and time.monotonic() < deadline:
            time.sleep(0.01)  # bounded drain of planning jobs already accepted
        self._inbox.put(None)
        self._stopping.set()
        for t in self._threads:
            t.join(timeout=max(0.1, deadline - time.monotonic()))
        log.info("dispatcher %s stopped", self.dispatcher_id)

    # -- helpers -------------------------------------------------------------------
    def header(self) -> Header:
        with self._seq_lock:
            seq = next(self._seq)
        return Header(sender=self.dispatcher_id, seq=seq, stamp=self.clock())

    def _options(self, algorithm: str | None = None, alpha: Any = None,
                 heuristic: str | None = None, max_expansions: int | None = None) -> PlanOptions:
        """The site's planner defaults, overridden by a request, clamped to server limits.

        Memoised by the request's values (PlanOptions is immutable; a few
        distinct combinations recur), so the hot path builds none.
        """
        memo_key = (algorithm, alpha, heuristic, max_expansions)
        known = self._options_memo.get(memo_key)
        if known is not None:
            return known
        budget = max_expansions or self.default_budget
        if self.max_expansions_cap is not None:
            budget = min(budget, self.max_expansions_cap)
        try:
            options = self.site.planner.options(
                algorithm=algorithm, alpha=alpha, heuristic=heuristic, max_expansions=budget,
                max_time_s=min(self.site.planner.max_time_s, self.plan_timeout_s))
        except PlannerError as exc:
            raise BadRequest(exc.message, field=exc.field) from exc
        if len(self._options_memo) < 1024:  # bounded: budgets are client-chosen numbers
            self._options_memo[memo_key] = options
        return options

    def _admit(self, jobs: int = 1) -> None:
        """Raise :class:`Overloaded` unless ``jobs`` more plans fit under the queue bound."""
        if self.pool.in_flight() + jobs > self.queue_bound:
            raise Overloaded(f"{self.pool.in_flight()} plans in flight (bound "
                             f"{self.queue_bound}); retry shortly")

    def _submit(self, terrain: Terrain, start: Cell, goal: Cell, profile: VehicleProfile,
                options: PlanOptions, done: Callable[[PlanOutcome], None]) -> None:
        self.pool.submit(PlanJob(job_id=next(self._job_ids), terrain_version=terrain.version,
                                 start=start, goal=goal, profile=profile, options=options), done)

    def _route(self, result: PlanResult, *, route_id: str, revision: int, cache_hit: bool,
               request_id: str | None = None, task_id: str | None = None,
               truck_id: str | None = None, leg: str | None = None) -> Route:
        return Route(header=self.header(), route_id=route_id, revision=revision,
                     request_id=request_id, task_id=task_id, truck_id=truck_id,
                     leg=leg,  # type: ignore[arg-type]
                     terrain_version=result.terrain_version, algorithm=result.algorithm,
                     profile=result.profile, optimal=result.optimal, waypoints=result.waypoints,
                     length_m=result.length_m, cost=result.cost, eta_s=result.eta_s,
                     max_grade_pct=result.max_grade_pct, nodes_expanded=result.nodes_expanded,
                     plan_ms=result.plan_ms, cache_hit=cache_hit)

    def _count_error(self, kind: str, error: Error) -> None:
        self.metrics.request(kind, error.code.value)
        self.metrics.error(error.code.value)

    # -- route requests (the transport's thread: the queryable is direct) ---------------------
    def _on_plan_query(self, query: Query, t0: float | None = None, retried: bool = False) -> None:
        """Answer a route request from the cache, refuse it, or hand it to the pool.

        Runs on the transport's thread (or the control thread for a retry), so
        it blocks on nothing and touches only thread-safe state: the current
        terrain (one attribute read), the cache, the metrics, the pool.
        """
        t0 = time.perf_counter() if t0 is None else t0
        try:
            req = decode(RouteRequest, query.payload)
            terrain = self.terrain
            start = cell_of_point(terrain, req.start, field="start")
            goal = cell_of_point(terrain, req.goal, field="goal")
            profile = self.site.profile(req.profile)
            options = self._options(req.algorithm, req.alpha, req.heuristic, req.max_expansions)
            key = RouteCache.key(terrain.version, start, goal, req.profile, options)
            cached = self.cache.lookup(key)
            self.metrics.cache(cached is not None)
            if cached is not None:
                result, tail = cached
                if tail is None:
                    assert result is not None
                    tail = route_tail(result)
                # a carried-over entry names the version it was planned on: the reply
                # names the current one, on which the route is still legal and optimal
                self._answer(query, req.request_id, terrain.version, tail, True, t0)
                return

            def done(outcome: PlanOutcome) -> None:
                if outcome.result is not None and outcome.route_tail is not None:
                    tail = outcome.route_tail
                    self.cache.put(key, outcome.result, tail)  # before any reply: repeats hit
                    self._answer(query, req.request_id, outcome.result.terrain_version,
                                 tail, False, t0)
                    self.metrics.plan_done(outcome.result.plan_ms, outcome.result.nodes_expanded)
                elif outcome.error is not None and outcome.error.code == ErrorCode.CONFLICT \
                        and not retried:
                    # the pool took a new terrain version while this request was resolved
                    # on the old one: resolve it again once the control thread has the swap
                    self._inbox.put(("retry_plan", (query, t0)))
                else:
                    assert outcome.error is not None
                    self._refuse(query, outcome.error, t0)

            self._admit()
            self._submit(terrain, start, goal, profile, options, done)
        except Exception as exc:  # every failure becomes one Error reply
            self._refuse(query, to_error(exc, context="route request"), t0)

    def _answer(self, query: Query, request_id: str, terrain_version: str, tail: bytes,
                cache_hit: bool, t0: float) -> None:
        with self._seq_lock:
            seq = next(self._seq)
        body = route_reply(sender=self.dispatcher_id, seq=seq, stamp=self.clock(),
                           request_id=request_id, terrain_version=terrain_version, tail=tail,
                           cache_hit=cache_hit)
        query.reply(self.keys.plan(), body)
        self.metrics.route_ok((time.perf_counter() - t0) * 1e3)

    def _refuse(self, query: Query, error: Error, t0: float) -> None:
        query.reply_err(encode(error))
        self._count_error("route", error)
        self.metrics.e2e((time.perf_counter() - t0) * 1e3)

    # -- other intake (bus delivery thread): post to the control thread ---------------------
    def _on_task(self, key: str, payload: bytes) -> None:
        self._inbox.put(("task", (key, payload)))

    def _on_truck_state(self, key: str, payload: bytes) -> None:
        self._inbox.put(("state", (key, payload)))

    def _on_trip(self, key: str, payload: bytes) -> None:
        self._inbox.put(("trip", (key, payload)))

    def _on_terrain_update(self, key: str, payload: bytes) -> None:
        self._inbox.put(("terrain", (key, payload)))

    def _on_status(self, key: str, payload: bytes) -> None:
        self._inbox.put(("status", (key, payload)))

    def _on_truck_alive(self, key: str, alive: bool) -> None:
        self._inbox.put(("truck_alive", (key, alive)))

    def _on_dispatcher_alive(self, key: str, alive: bool) -> None:
        self._inbox.put(("dispatcher_alive", (key, alive)))

    # -- control thread ----------------------------------------------------------------
    def _control_loop(self) -> None:
        handlers: dict[str, Callable[..., None]] = {
            "task": self._handle_task, "state": self._handle_state, "trip": self._handle_trip,
            "terrain": self._handle_terrain, "truck_alive": self._handle_truck_alive,
            "status": self._handle_status,
            "dispatcher_alive": self._handle_dispatcher_alive, "planned": self._handle_planned,
            "candidates": self._handle_candidates,
            "retry_plan": lambda query, t0: self._on_plan_query(query, t0, retried=True),
        }
        while True:
            item = self._inbox.get()
            if item is None:
                return
            kind, args = item
            try:
                handlers[kind](*args)
            except Exception as exc:
                err = to_error(exc, context=f"control {kind}")
                self._count_error(kind, err)

    def _publish_status(self, rec: _Task) -> None:
        status = TaskStatus(header=self.header(), task_id=rec.task.task_id, status=rec.status,
                            truck_id=rec.truck_id,
                            route_ids=tuple(leg.route_id for leg in rec.legs if leg.route),
                            eta_s=rec.eta_s, error=rec.error)
        self.bus.put(self.keys.task_status(rec.task.task_id), encode(status))

    def _fail(self, rec: _Task, error: Error) -> None:
        rec.status, rec.error = "failed", error
        self._count_error("task", error)
        self._release_truck(rec)
        self._publish_status(rec)
        log.info("task %s failed: %s %s", rec.task.task_id, error.code.value, error.message)

    # -- ownership (docs/DISPATCHER.md, "Multiple dispatchers") --------------------------
    def _truck_owner(self, truck_id: str) -> str:
        """The alive dispatcher at index ``crc32(truck_id) % n`` of the sorted alive ids."""
        alive = sorted(self._dispatchers)
        return alive[zlib.crc32(truck_id.encode()) % len(alive)]

    def _owns_truck(self, truck_id: str) -> bool:
        return self._truck_owner(truck_id) == self.dispatcher_id

    def _task_owner(self, task: HaulTask | None, key_id: str) -> str:
        """Who handles a task message.

        A task naming a truck of the fleet: that truck's owner. Any other (an
        unnamed task, a bad payload, an unknown truck): the dispatcher at index
        ``crc32(task_id) % m`` of the sorted alive ids that own at least one
        truck of the fleet (all of them when none does).
        """
        if task is not None and task.truck_id is not None and task.truck_id in self._trucks:
            return self._truck_owner(task.truck_id)
        owners = sorted({self._truck_owner(t) for t in self._trucks}) or sorted(self._dispatchers)
        return owners[zlib.crc32(key_id.encode()) % len(owners)]

    @staticmethod
    def _busy_elsewhere(truck: _Truck) -> str | None:
        """The task another dispatcher gave ``truck`` that it has not finished, if any."""
        return truck.foreign_task

    def _refuse_task(self, task_id: str, error: Error) -> None:
        """A failed status for a task message that was not taken (no task record)."""
        self._count_error("task", error)
        self.bus.put(self.keys.task_status(task_id), encode(TaskStatus(
            header=self.header(), task_id=task_id, status="failed", error=error)))

    def _handle_task(self, key: str, payload: bytes) -> None:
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
            if self._task_owner(task, key_id) != self.dispatcher_id:
                return
            if self._foreign_tasks.get(key_id) in self._dispatchers:
                return  # another alive dispatcher holds it (taken before a membership change)
        try:
            check_id(key_id, "task_id")
        except ValueError as exc:  # no status key can be built for it: count and drop
            self._count_error("task", to_error(BadRequest(str(exc), field="task_id")))
            log.info("task on key %s dropped: %s", key, exc)
            return
        if task is None:
            assert problem is not None
            self._refuse_task(key_id, to_error(problem))
            return
        known = self._tasks.get(task.task_id)
        if known is not None:
            if known.content == task.content_key():
                self.metrics.request("task", "repeat")
                self._publish_status(known)
            else:
                self._refuse_task(task.task_id, to_error(Conflict(
                    f"task {task.task_id!r} exists with different content; the original "
                    f"stands (status {known.status})", field="task_id")))
                self._publish_status(known)
            return
        rec = _Task(task=task, content=task.content_key())
        self._tasks[task.task_id] = rec
        self.metrics.request("task", "accepted")
        self._publish_status(rec)
        try:
            cell_of_point(self.terrain, task.origin, field="origin")
            cell_of_point(self.terrain, task.destination, field="destination")
            if task.truck_id is not None:
                truck = self._trucks.get(task.truck_id)
                if truck is None:
                    raise BadRequest(f"unknown truck {task.truck_id!r}; the fleet is "
                                     f"{', '.join(sorted(self._trucks))}", field="truck_id")
                busy = truck.task_id or self._busy_elsewhere(truck)
                if busy is not None or truck.offline:
                    why = f"busy with task {busy}" if busy else "offline"
                    raise Conflict(f"truck {truck.truck_id} is {why}", field="truck_id")
                self._assign(rec, truck)
            else:
                self._pending.append(task.task_id)
                self._dispatch_pending()
        except Exception as exc:
            self._fail(rec, to_error(exc, context=f"task {task.task_id}"))

    def _truck_cell(self, truck: _Truck) -> Cell:
        if truck.state is not None:
            return self.terrain.cell_of_world(truck.state.x, truck.state.y, field="truck")
        return self.terrain.cell_of_location(truck.start, field="truck")

    def _free_trucks(self) -> list[_Truck]:
        """Trucks this dispatcher owns, without a task (of any dispatcher) and not offline."""
        return [t for t in self._trucks.values() if t.task_id is None and not t.offline
                and self._busy_elsewhere(t) is None and self._owns_truck(t.truck_id)]

    def _dispatch_pending(self) -> None:
        """Offer the oldest, highest-priority waiting task to the free trucks."""
        if not self._pending:
            return
        free = [t for t in self._free_trucks() if t.alive]
        if not free:
            return
        self._pending.sort(key=lambda tid: -self._tasks[tid].task.priority)
        task_id = self._pending.pop(0)
        try:
            self._admit(len(free))
        except Overloaded as exc:
            self._fail(self._tasks[task_id], to_error(exc))
            return
        rec = self._tasks[task_id]
        origin = cell_of_point(self.terrain, rec.task.origin, field="origin")
        options = self._options()
        answers: dict[str, PlanOutcome] = {}
        lock = threading.Lock()

        def collect(truck_id: str) -> Callable[[PlanOutcome], None]:
            def done(outcome: PlanOutcome) -> None:
                with lock:
                    answers[truck_id] = outcome
                    complete = len(answers) == len(free)
                if complete:
                    self._inbox.put(("candidates", (task_id, dict(answers))))
            return done

        rec.status = "accepted"
        for truck in free:
            truck.task_id = task_id  # reserved while candidates are planned
            self._submit(self.terrain, self._truck_cell(truck), origin,
                         self.site.profile_for(truck.truck_id, loaded=False), options,
                         collect(truck.truck_id))

    def _handle_candidates(self, task_id: str, answers: dict[str, PlanOutcome]) -> None:
        rec = self._tasks[task_id]
        for truck_id in answers:
            if self._trucks[truck_id].task_id == task_id:
                self._trucks[truck_id].task_id = None
        eligible = {tid: o for tid, o in answers.items() if self._trucks[tid].alive
                    and self._trucks[tid].task_id is None
                    and self._busy_elsewhere(self._trucks[tid]) is None
                    and self._owns_truck(tid)}  # still free and still ours
        ok = {tid: o for tid, o in eligible.items() if o.result is not None}
        if not ok and not eligible:  # every candidate was taken or went away: wait again
            self._pending.insert(0, task_id)
            self._dispatch_pending()
            return
        if not ok:
            errors = [o.error for o in answers.values() if o.error is not None]
            self._fail(rec, errors[0] if errors else Error(
                code=ErrorCode.UNREACHABLE, message="no alive truck can reach the origin"))
            self._dispatch_pending()
            return
        best = min(ok, key=lambda tid: (ok[tid].result.eta_s, tid))  # type: ignore[union-attr]
        try:
            self._assign(rec, self._trucks[best])
        except Exception as exc:  # e.g. overloaded: fail it, as the named-truck path does
            self._fail(rec, to_error(exc, context=f"task {task_id}"))
        self._dispatch_pending()

    def _assign(self, rec: _Task, truck: _Truck) -> None:
        """Plan both legs for ``truck``: its position to the origin (empty), then the haul."""
        self._admit(2)
        task = rec.task
        truck.task_id = task.task_id
        rec.truck_id = truck.truck_id
        origin = cell_of_point(self.terrain, task.origin, field="origin")
        destination = cell_of_point(self.terrain, task.destination, field="destination")
        rec.legs = [
            _Leg(f"{task.task_id}.to_origin", task.task_id, truck.truck_id, "to_origin", origin,
                 self.site.profile_for(truck.truck_id, loaded=False)),
            _Leg(f"{task.task_id}.haul", task.task_id, truck.truck_id, "haul", destination,
                 self.site.profile_for(truck.truck_id, loaded=True)),
        ]
        starts = [self._truck_cell(truck), origin]
        for leg, start in zip(rec.legs, starts, strict=True):
            self._plan_leg(leg, start)

    def _plan_leg(self, leg: _Leg, start: Cell) -> None:
        terrain = self.terrain
        leg.start = start
        self._submit(terrain, start, leg.goal, leg.profile, self._options(),
                     lambda outcome: self._inbox.put(("planned", (leg, terrain, outcome))))

    def _handle_planned(self, leg: _Leg, terrain: Terrain, outcome: PlanOutcome) -> None:
        rec = self._tasks.get(leg.task_id)
        if rec is None or rec.status in ("failed", "done") or rec.truck_id != leg.truck_id:
            return
        if terrain.version != self.terrain.version and leg.start is not None:
            self._plan_leg(leg, leg.start)  # planned on a version replaced meanwhile: again
            return
        if outcome.error is not None or outcome.result is None:
            self._fail(rec, outcome.error or Error(code=ErrorCode.INTERNAL, message="no result"))
            return
        result = outcome.result
        self.metrics.plan_done(result.plan_ms, result.nodes_expanded)
        revision = leg.route.revision + 1 if leg.route is not None else 1
        leg.route = self._route(result, route_id=leg.route_id, revision=revision,
                                cache_hit=False, task_id=leg.task_id, truck_id=leg.truck_id,
                                leg=leg.leg)
        leg.cells = np.asarray(result.cells, dtype=np.int64)
        self._versions.setdefault(terrain.version, terrain)
        if revision == 1 and not all(leg.route is not None for leg in rec.legs):
            return  # wait for the other leg before publishing either
        if revision == 1:
            rec.status = "planned"
            rec.eta_s = sum(leg.route.eta_s for leg in rec.legs if leg.route)
            self._publish_status(rec)
            for each in rec.legs:
                self._publish_route(each)
            rec.status = "assigned"
            self._publish_status(rec)
        else:
            self._publish_route(leg)
        self._release_versions()

    def _publish_route(self, leg: _Leg) -> None:
        assert leg.route is not None
        self.bus.put(self.keys.truck_route(leg.truck_id), encode(leg.route))
        self.metrics.route_published()
        log.info("route %s rev %d -> %s (task %s, terrain %s)", leg.route_id,
                 leg.route.revision, leg.truck_id, leg.task_id, leg.route.terrain_version)

    def _release_truck(self, rec: _Task) -> None:
        if rec.truck_id is not None:
            truck = self._trucks.get(rec.truck_id)
            if truck is not None and truck.task_id == rec.task.task_id:
                truck.task_id = None

    def _handle_state(self, key: str, payload: bytes) -> None:
        state = decode(TruckState, payload)
        truck = self._trucks.get(state.truck_id)
        if truck is None:
            self.metrics.request("state", "unknown_truck")
            return
        # a position off the map would make every plan from this truck fail: refuse it here
        self.terrain.cell_of_world(state.x, state.y, field="truck_state")
        was_new = truck.state is None
        truck.state = state
        freed = self._note_foreign_state(truck, state)
        rec = self._tasks.get(state.task_id) if state.task_id else None
        if (rec is not None and rec.status == "assigned" and rec.truck_id == state.truck_id
                and state.status not in ("idle",)):
            rec.status = "in_progress"
            self._publish_status(rec)
        mine = self._tasks.get(truck.task_id) if truck.task_id else None
        if mine is not None and mine.hauled and state.done_with(mine.task.task_id):
            self._finish(mine)
        elif was_new or freed:
            self._dispatch_pending()

    def _note_foreign_state(self, truck: _Truck, state: TruckState) -> bool:
        """Track a task another dispatcher gave ``truck`` from its state; True once it ended."""
        if state.task_id is not None and state.task_id not in self._tasks:
            truck.foreign_task, truck.foreign_started = state.task_id, True
            return False
        if truck.foreign_task is not None and truck.foreign_started \
                and state.done_with(truck.foreign_task):
            truck.foreign_task, truck.foreign_started = None, False
            return True
        return False

    def _handle_status(self, key: str, payload: bytes) -> None:
        """Another dispatcher's task status: which truck it gave a task, and when that ended."""
        try:
            status = decode(TaskStatus, payload)
        except ValidationError:  # not ours to refuse: whoever sent it is no dispatcher
            log.debug("task status on %s ignored: not a TaskStatus", key)
            return
        if status.header.sender == self.dispatcher_id or status.task_id in self._tasks:
            return
        if status.status != "failed" or status.truck_id is not None:  # not a refused message
            self._foreign_tasks.setdefault(status.task_id, status.header.sender)
        truck = self._trucks.get(status.truck_id or "")
        if truck is None:
            return
        if status.status in ("assigned", "in_progress"):
            if truck.foreign_task != status.task_id:
                truck.foreign_task, truck.foreign_started = status.task_id, False
        elif status.status in ("done", "failed") and truck.foreign_task == status.task_id:
            truck.foreign_task, truck.foreign_started = None, False
            self._dispatch_pending()

    def _handle_trip(self, key: str, payload: bytes) -> None:
        trip = decode(TripReport, payload)
        rec = self._tasks.get(trip.task_id) if trip.task_id else None
        if rec is None or rec.truck_id != trip.truck_id:
            self.metrics.request("trip", "unknown_task")
            return
        for leg in rec.legs:
            if leg.route_id == trip.route_id:
                leg.done = True
        if trip.leg == "haul" and rec.status not in ("failed", "done"):
            rec.hauled = True  # at the dump: done once the truck reports it has dumped
            truck = self._trucks[trip.truck_id]
            if truck.state is not None and truck.state.header.seq > trip.header.seq \
                    and truck.state.done_with(rec.task.task_id):
                self._finish(rec)  # the idle report overtook the trip report

    def _finish(self, rec: _Task) -> None:
        """The task's load is dumped: ``done``, and its truck is free."""
        rec.status = "done"
        self._release_truck(rec)
        self._publish_status(rec)
        self._release_versions()
        self._dispatch_pending()

    def _handle_truck_alive(self, key: str, alive: bool) -> None:
        truck = self._trucks.get(key.rsplit("/", 1)[-1])
        if truck is None:
            return
        truck.alive = alive
        truck.was_alive |= alive
        if alive:
            self._dispatch_pending()
        else:
            log.info("truck %s offline", truck.truck_id)

    def _handle_dispatcher_alive(self, key: str, alive: bool) -> None:
        other = key.rsplit("/", 1)[-1]
        before = sorted(self._dispatchers)
        if alive:
            self._dispatchers.add(other)
        elif other != self.dispatcher_id:
            self._dispatchers.discard(other)
        if sorted(self._dispatchers) != before:
            log.info("dispatchers alive: %s; this one owns %d trucks",
                     ", ".join(sorted(self._dispatchers)),
                     sum(self._owns_truck(t) for t in self._trucks))
            # tell a newcomer (or a new owner) which trucks this one keeps busy
            for rec in self._tasks.values():
                if rec.status in ("assigned", "in_progress"):
                    self._publish_status(rec)
            self._dispatch_pending()  # trucks it has just taken over may be free

    def _handle_terrain(self, key: str, payload: bytes) -> None:
        try:
            update = decode(TerrainUpdate, payload)
            edit = apply_update(self.terrain, update)
        except Exception as exc:
            self._count_error("terrain", to_error(exc, context="terrain update"))
            return
        if not edit.changed.any():
            self.metrics.request("terrain", "unchanged")
            return
        old = self.terrain
        self.pool.set_terrain(edit.terrain)
        self.terrain = edit.terrain
        self._versions[edit.terrain.version] = edit.terrain
        touched = _touching(edit.changed)
        if all(op.op == "block" for op in update.ops):
            kept, dropped = self.cache.carry_over(old.version, edit.terrain.version, touched)
        else:  # an unblock or a new elevation may open better routes anywhere
            kept, dropped = 0, self.cache.drop_version(old.version)
        self.metrics.request("terrain", "applied")
        log.info("terrain update %s: %s -> %s, %d cells changed; cached routes: %d kept, "
                 "%d dropped", update.update_id, old.version, edit.terrain.version,
                 int(edit.changed.sum()), kept, dropped)
        self._replan_crossing(touched)
        self._release_versions()

    def _replan_crossing(self, touched: NDArray[np.bool_]) -> None:
        for rec in self._tasks.values():
            if rec.status not in ("planned", "assigned", "in_progress") or rec.truck_id is None:
                continue
            truck = self._trucks[rec.truck_id]
            for i, leg in enumerate(rec.legs):
                if leg.done or leg.cells is None:
                    continue
                if not touched[leg.cells[:, 1], leg.cells[:, 0]].any():
                    continue
                on_it = truck.state is not None and truck.state.route_id == leg.route_id
                start = self._truck_cell(truck) if on_it or i == 0 else rec.legs[i - 1].goal
                self._plan_leg(leg, start)

    def _release_versions(self) -> None:
        """Forget terrain versions that no live route names (the current one stays)."""
        used = {self.terrain.version}
        for rec in self._tasks.values():
            if rec.status in ("planned", "assigned", "in_progress"):
                used.update(leg.route.terrain_version for leg in rec.legs if leg.route)
        for version in list(self._versions):
            if version not in used:
                del self._versions[version]

    # -- metrics thread --------------------------------------------------------------
    def _metrics_loop(self) -> None:
        while not self._stopping.wait(self.metrics_interval_s):
            try:
                self.publish_metrics()
            except Exception as exc:
                to_error(exc, context="metrics")

    def publish_metrics(self) -> None:
        self.metrics.set_queue_depth(self.pool.in_flight())
        self.metrics.set_trucks_alive(sum(t.alive for t in self._trucks.values()))
        self.metrics.set_tasks_active(sum(r.status in ("accepted", "planned", "assigned",
                                                       "in_progress")
                                          for r in list(self._tasks.values())))
        snap = self.metrics.snapshot(self.header(), self.terrain.version, self.pool.workers)
        self.bus.put(self.keys.metrics(self.dispatcher_id), encode(snap))

    @property
    def terrain_versions(self) -> tuple[str, ...]:
        """Versions still held: the current one and those live routes name."""
        return tuple(self._versions)


def _touching(changed: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Changed cells and their 8 neighbours: a diagonal move past a changed corner is affected."""
    out = changed.copy()
    out[1:, :] |= changed[:-1, :]
    out[:-1, :] |= changed[1:, :]
    out2 = out.copy()
    out2[:, 1:] |= out[:, :-1]
    out2[:, :-1] |= out[:, 1:]
    return out2
