"""The Dispatcher over the in-memory bus: routes, haul tasks, trucks, terrain updates, metrics.

Every test starts a :class:`~dispatcher.service.Dispatcher` on the built-in
``demo`` site with a client session and a :class:`Recorder` subscribed to
``mine/demo/**`` on the same in-memory network. The oracle for every route is
:func:`planner.answer.answer` called directly, without distance fields, with the
inputs the dispatcher uses (the site's terrain or its edited copy from
:func:`~dispatcher.terrain_edit.apply_update`, the site's profile, the site's planner
defaults); no golden numbers. The demo site has roads, so its routes are drivable
polylines (their cells are those under the waypoints); tests of service mechanics on
arbitrary cells use ``OPEN``, the demo without roads.

Synchronisation: waits are conditions on what the recorder has seen, with a
timeout; loops are bounded. Where a test needs to know that the control
thread has handled everything sent before, it re-sends a task it already
sent (same content): the dispatcher answers a repeat by re-publishing the
task's status, in inbox order, so once that status arrives every earlier
message has been handled. Tests that need planning jobs to wait use
:class:`HeldPool`, a planner pool that holds jobs until released; with it,
:meth:`Rig.quiesce` waits until the dispatcher has nothing left to do.

With two dispatchers on one network, ``_owner`` is the documented
self-selection (index ``crc32(id) % n`` of the sorted alive ids) applied to
the truck a task names, else to the task id.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import queue
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, TypeVar

import numpy as np
import pytest
from pydantic import BaseModel

from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome, ThreadPool
from dispatcher.pool.base import outcome_of, plan_job
from dispatcher.protocol import (
    Error,
    ErrorCode,
    Header,
    Keys,
    Metrics,
    Route,
    TaskStatus,
    TerrainUpdate,
    TripReport,
    TruckState,
    decode,
    encode,
)
from dispatcher.route_cache import RouteCache
from dispatcher.server import site_fields
from dispatcher.service import Dispatcher
from dispatcher.site import MIN_EXPANSION_BUDGET, PlannerDefaults, Site, builtin_site
from dispatcher.store import SqliteStore, StoreError, TaskStore, open_store
from dispatcher.terrain_edit import apply_update
from dispatcher.transport import Closeable, InMemoryBus, key_matches
from planner import Cell, PlanResult, Terrain
from planner.answer import answer
from planner.errors import PlannerError
from planner.fields import FieldSet, field_kinds

TIMEOUT = 30.0  # the longest any single condition is waited for (generous: busy machines)
KEYS = Keys()
SITE = builtin_site("demo")
OPEN = builtin_site("demo", roads=False)  # no roads, all open ground: edits on arbitrary cells
LOC: dict[str, Cell] = dict(SITE.terrain.locations)

M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")
Point = str | Cell  # a location name or a (col, row) cell
Done = Callable[[PlanOutcome], None]


# -- oracle and geometry ----------------------------------------------------------------
def cell_of(p: Point) -> Cell:
    return LOC[p] if isinstance(p, str) else (int(p[0]), int(p[1]))


def oracle(start: Point, goal: Point, profile: str = "loaded",
           terrain: Terrain | None = None, site: Site = SITE, **options: Any) -> PlanResult:
    """planner.answer.answer with the dispatcher's inputs: ``site``'s terrain (or ``terrain``,
    an edited copy), profile and planner defaults (on the demo's roads: the drivable
    polyline of the search's grid path; on ``OPEN``: the grid path)."""
    terrain = site.terrain if terrain is None else terrain
    return answer(terrain, cell_of(start), cell_of(goal), site.profile(profile),
                  site.planner.options(**options), fields=FieldSet(terrain.version))


def route_cells(route: Route) -> list[Cell]:
    """The cells under a route's waypoints (updates never move cell centres)."""
    return [SITE.terrain.cell_of_world(x, y) for x, y, _ in route.waypoints]


def rect_cells(rect: tuple[int, int, int, int]) -> set[Cell]:
    c0, r0, c1, r1 = rect
    return {(c, r) for c in range(c0, c1 + 1) for r in range(r0, r1 + 1)}


def chebyshev(cells: list[Cell] | tuple[Cell, ...], rect: tuple[int, int, int, int]) -> int:
    """Smallest Chebyshev distance from any of ``cells`` to the rectangle."""
    c0, r0, c1, r1 = rect
    return min(max(max(c0 - c, 0, c - c1), max(r0 - r, 0, r - r1)) for c, r in cells)


def block(update_id: str, *rects: tuple[int, int, int, int]) -> dict[str, Any]:
    return {"update_id": update_id,
            "ops": [{"op": "block", "region": {"rect": list(r)}} for r in rects]}


def edited(update: dict[str, Any], terrain: Terrain = SITE.terrain) -> Terrain:
    """The oracle's copy of the terrain after ``update``."""
    return apply_update(terrain, TerrainUpdate.model_validate(update)).terrain


def block_across(route: list[Cell] | tuple[Cell, ...], *, avoid: tuple[tuple[Cell, ...], ...] = (),
                 half: int = 1, site: Site = SITE) -> tuple[int, int, int, int]:
    """A (2 half + 1)^2 block on a middle cell of ``route`` that leaves the route's ends
    reachable on ``site``, touches no location and stays 3+ cells away from the ``avoid``
    routes."""
    n = len(route)
    for i in sorted(range(n // 4, 3 * n // 4), key=lambda i: abs(i - n // 2)):
        c, r = route[i]
        rect = (c - half, r - half, c + half, r + half)
        if rect_cells(rect) & set(LOC.values()):
            continue
        if any(chebyshev(other, rect) <= 2 for other in avoid):
            continue
        try:
            oracle(route[0], route[-1], terrain=edited(block("probe", rect), site.terrain),
                   site=site)
        except PlannerError:  # e.g. the block cuts a ramp: unreachable
            continue
        return rect
    raise AssertionError("no block position found on the route")  # pragma: no cover


# -- a planner pool that holds jobs ---------------------------------------------------------
class HeldPool(PlannerPool):
    """A PlannerPool that holds every accepted job until :meth:`release`.

    Same contract as ThreadPool (one outcome per job, ``conflict`` for a job
    naming a version that is not current, a job runs on the version it was
    accepted on), except that a job counts as in flight until its callback
    has returned. ``set_terrain_gate``, when set, is waited on inside
    :meth:`set_terrain` after the switch (to widen a race on purpose).
    """

    def __init__(self, terrain: Terrain, workers: int = 2) -> None:
        self.workers = workers
        self._terrain = terrain
        self._cv = threading.Condition()
        self._held: list[tuple[PlanJob, Terrain | None, Done]] = []
        self._in_flight = 0
        self.submitted: list[PlanJob] = []
        self.set_terrain_entered = threading.Event()
        self.set_terrain_gate: threading.Event | None = None
        self.holding = True
        self._executor = ThreadPoolExecutor(workers, thread_name_prefix="held-plan")

    def submit(self, job: PlanJob, done: Done) -> None:
        with self._cv:
            terrain = self._terrain if job.terrain_version == self._terrain.version else None
            self.submitted.append(job)
            self._in_flight += 1
            self._cv.notify_all()
            if self.holding:
                self._held.append((job, terrain, done))
                return
        self._executor.submit(self._run, job, terrain, done)

    def pass_through(self) -> None:
        """Stop holding: run what is held and every later job at once."""
        with self._cv:
            self.holding = False
        self.release()

    def wait_held(self, n: int) -> list[PlanJob]:
        with self._cv:
            assert self._cv.wait_for(lambda: len(self._held) >= n, TIMEOUT), (
                f"{len(self._held)} of {n} jobs held after {TIMEOUT} s")
            return [job for job, _, _ in self._held]

    def release(self, where: Callable[[PlanJob], bool] = lambda job: True) -> int:
        """Run the held jobs matching ``where``; returns how many."""
        with self._cv:
            go = [h for h in self._held if where(h[0])]
            self._held = [h for h in self._held if not where(h[0])]
        for job, terrain, done in go:
            self._executor.submit(self._run, job, terrain, done)
        return len(go)

    def _run(self, job: PlanJob, terrain: Terrain | None, done: Done) -> None:
        result, error = plan_job(terrain, job)  # the pools' own planning call and encoder
        now = time.monotonic()
        try:
            done(outcome_of(job, result, error, submitted=now, started=now, worker_ms=0.0,
                            worker="held"))
        finally:
            with self._cv:
                self._in_flight -= 1
                self._cv.notify_all()

    def set_terrain(self, terrain: Terrain) -> None:
        with self._cv:
            self._terrain = terrain
        self.set_terrain_entered.set()
        if self.set_terrain_gate is not None:
            assert self.set_terrain_gate.wait(TIMEOUT), "set_terrain gate never opened"

    def in_flight(self) -> int:
        with self._cv:
            return self._in_flight

    def wait_idle(self) -> None:
        with self._cv:
            assert self._cv.wait_for(lambda: self._in_flight == 0 and not self._held, TIMEOUT), (
                f"{self._in_flight} jobs still in flight after {TIMEOUT} s")

    def close(self) -> None:
        self.pass_through()
        self._executor.shutdown(wait=True)


# -- the recorder -----------------------------------------------------------------------
class Recorder:
    """Every put under ``mine/demo/**`` and every liveliness change, in arrival order."""

    def __init__(self, bus: InMemoryBus) -> None:
        self._cv = threading.Condition(threading.RLock())
        self.puts: list[tuple[str, bytes]] = []
        self.alive: list[tuple[str, bool]] = []
        self._handles = [bus.subscribe(f"{KEYS.root}/**", self._on_put),
                         bus.watch_alive(f"{KEYS.root}/alive/**", self._on_alive)]

    def _on_put(self, key: str, payload: bytes) -> None:
        with self._cv:
            self.puts.append((key, payload))
            self._cv.notify_all()

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._cv:
            self.alive.append((key, alive))
            self._cv.notify_all()

    def close(self) -> None:
        for h in self._handles:
            h.close()

    def wait(self, cond: Callable[[], T | None], what: str | Callable[[], str],
             timeout: float = TIMEOUT) -> T:
        """Wait until ``cond()`` is truthy (it runs under the recorder's lock); return it.

        ``what`` describes the condition for the failure message (a callable is
        called then, to show the state at the timeout)."""
        found: list[T] = []

        def check() -> bool:
            value = cond()
            if value:
                found.append(value)
                return True
            return False

        with self._cv:
            if not self._cv.wait_for(check, timeout):
                recent = [k for k, _ in self.puts[-8:]]
                what = what() if callable(what) else what
                raise AssertionError(f"timed out after {timeout} s waiting for {what}; "
                                     f"{len(self.puts)} puts seen, the last on {recent}")
            return found[0]

    # decoded views
    def messages(self, key_expr: str, model: type[M]) -> list[M]:
        with self._cv:
            return [decode(model, p) for k, p in self.puts if key_matches(key_expr, k)]

    def statuses(self, task_id: str) -> list[TaskStatus]:
        return self.messages(KEYS.task_status(task_id), TaskStatus)

    def states(self, task_id: str) -> list[str]:
        return [s.status for s in self.statuses(task_id)]

    def routes(self, truck_id: str = "*") -> list[Route]:
        key = KEYS.truck_routes_all() if truck_id == "*" else KEYS.truck_route(truck_id)
        return self.messages(key, Route)

    def metrics(self, dispatcher_id: str = "d1") -> list[Metrics]:
        return self.messages(KEYS.metrics(dispatcher_id), Metrics)

    def wait_status(self, task_id: str, status: str, *, count: int = 1) -> TaskStatus:
        """The ``count``-th status ``status`` of the task."""
        def found() -> TaskStatus | None:
            hits = [s for s in self.statuses(task_id) if s.status == status]
            return hits[count - 1] if len(hits) >= count else None
        return self.wait(found, lambda: f"status #{count} {status!r} of task {task_id} "
                                        f"(seen {self.states(task_id)})")

    def wait_n_statuses(self, task_id: str, n: int) -> list[TaskStatus]:
        def found() -> list[TaskStatus] | None:
            got = self.statuses(task_id)
            return got if len(got) >= n else None
        return self.wait(found, lambda: f"{n} statuses of task {task_id} "
                                        f"(seen {self.states(task_id)})")

    def wait_route(self, route_id: str, revision: int = 1, truck_id: str = "*") -> Route:
        def found() -> Route | None:
            hits = [r for r in self.routes(truck_id)
                    if r.route_id == route_id and r.revision == revision]
            return hits[0] if hits else None
        return self.wait(found, f"route {route_id} revision {revision}")

    def wait_metrics(self, cond: Callable[[Metrics], bool], what: str,
                     dispatcher_id: str = "d1") -> Metrics:
        def found() -> Metrics | None:
            hits = [m for m in self.metrics(dispatcher_id) if cond(m)]
            return hits[-1] if hits else None
        def last() -> Metrics | None:
            seen = self.metrics(dispatcher_id)
            return seen[-1] if seen else None
        return self.wait(found, lambda: f"metrics of {dispatcher_id} with {what} "
                                        f"(last: {last()})")

    def wait_alive(self, key: str, alive: bool) -> None:
        self.wait(lambda: (key, alive) in self.alive, f"liveliness {key} -> {alive}")


def poll(cond: Callable[[], T | None], what: str | Callable[[], str],
         timeout: float = TIMEOUT) -> T:
    """Wait (polling every 20 ms) until ``cond()`` is truthy; for state off the bus."""
    deadline = time.monotonic() + timeout
    while not (value := cond()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for "
                                 f"{what() if callable(what) else what}")
        time.sleep(0.02)
    return value


# -- the rig: a dispatcher and a client ---------------------------------------------------------
def loc(name: str) -> dict[str, Any]:
    return {"location": name}


def route_request(start: dict[str, Any] | str, goal: dict[str, Any] | str,
                  request_id: str = "r1", **fields: Any) -> dict[str, Any]:
    return {"request_id": request_id, "start": loc(start) if isinstance(start, str) else start,
            "goal": loc(goal) if isinstance(goal, str) else goal, **fields}


def haul_task(task_id: str, origin: dict[str, Any] | str = "shovel-1",
              destination: dict[str, Any] | str = "crusher", truck_id: str | None = None,
              **fields: Any) -> dict[str, Any]:
    task: dict[str, Any] = {
        "task_id": task_id, "origin": loc(origin) if isinstance(origin, str) else origin,
        "destination": loc(destination) if isinstance(destination, str) else destination,
        **fields}
    if truck_id is not None:
        task["truck_id"] = truck_id
    return task


def raw(payload: dict[str, Any] | bytes) -> bytes:
    return payload if isinstance(payload, bytes) else json.dumps(payload).encode()


@dataclass
class Rig:
    dispatcher: Dispatcher
    bus: InMemoryBus  # the dispatcher's session
    client: InMemoryBus
    rec: Recorder
    pool: PlannerPool
    _seq: int = 0
    _tokens: list[Closeable] = field(default_factory=list)
    _first_sent: dict[str, bytes] = field(default_factory=dict)

    @property
    def held(self) -> HeldPool:
        assert isinstance(self.pool, HeldPool)
        return self.pool

    def request(self, payload: dict[str, Any] | bytes, timeout: float = TIMEOUT) -> Route | Error:
        """One route request; asserts exactly one answer came, within ``timeout``."""
        replies = self.client.get(KEYS.plan(), raw(payload), timeout_s=timeout)
        assert len(replies) == 1, f"expected exactly one answer, got {replies}"
        reply = replies[0]
        assert reply.payload != b"Timeout", "the request was not answered in time"
        if reply.ok:
            assert reply.key == KEYS.plan()
            return decode(Route, reply.payload)
        return decode(Error, reply.payload)

    def route(self, payload: dict[str, Any] | bytes) -> Route:
        got = self.request(payload)
        assert isinstance(got, Route), f"expected a route, got {got}"
        return got

    def error(self, payload: dict[str, Any] | bytes) -> Error:
        got = self.request(payload)
        assert isinstance(got, Error), f"expected an error, got {got}"
        return got

    def put_task(self, task_id: str, origin: dict[str, Any] | str = "shovel-1",
                 destination: dict[str, Any] | str = "crusher", truck_id: str | None = None,
                 **fields: Any) -> None:
        self.put_raw_task(task_id, haul_task(task_id, origin, destination, truck_id, **fields))

    def put_raw_task(self, key_id: str, payload: dict[str, Any] | bytes) -> None:
        self._first_sent.setdefault(key_id, raw(payload))
        self.client.put(f"{KEYS.root}/tasks/{key_id}", raw(payload))

    def header(self, sender: str) -> Header:
        self._seq += 1
        return Header(sender=sender, seq=self._seq, stamp=datetime.now(UTC))

    def alive(self, truck_id: str) -> Closeable:
        token = self.client.token(KEYS.alive_truck(truck_id))
        self._tokens.append(token)
        return token

    def report(self, truck_id: str, at: Point, status: str = "idle", **fields: Any) -> None:
        x, y, z = SITE.terrain.world(*cell_of(at))
        state = TruckState(header=self.header(truck_id), truck_id=truck_id, x=x, y=y, z=z,
                           status=status, **fields)  # type: ignore[arg-type]
        self.client.put(KEYS.truck_state(truck_id), encode(state))

    def trip(self, route: Route) -> None:
        assert route.truck_id is not None
        report = TripReport(header=self.header(route.truck_id), truck_id=route.truck_id,
                            route_id=route.route_id, revision=route.revision,
                            task_id=route.task_id, leg=route.leg, loaded=route.leg == "haul",
                            planned_eta_s=route.eta_s, travel_time_s=route.eta_s,
                            length_m=route.length_m)
        self.client.put(KEYS.truck_trip(route.truck_id), encode(report))

    def update_terrain(self, update: dict[str, Any] | bytes) -> None:
        self.client.put(KEYS.terrain_updates(), raw(update))

    def wait_terrain(self, version: str) -> Metrics:
        """Wait until the dispatcher serves terrain ``version`` (its metrics name it)."""
        return self.rec.wait_metrics(lambda m: m.terrain_version == version,
                                     f"terrain {version}", self.dispatcher.dispatcher_id)

    def barrier(self, task_id: str) -> TaskStatus:
        """Re-send task ``task_id`` as first sent; once its re-published status arrives, the
        control thread has handled everything sent before. Returns that status."""
        n = len(self.rec.statuses(task_id))
        self.client.put(KEYS.task(task_id), self._first_sent[task_id])
        return self.rec.wait_n_statuses(task_id, n + 1)[n]

    def quiesce(self, task_id: str) -> None:
        """Wait until the dispatcher has nothing left to do (needs a pass-through HeldPool
        and a task ``task_id`` it owns): no job in flight, every outcome handled, and
        handling them submitted no new job."""
        pool = self.held
        for _ in range(10):
            n = len(pool.submitted)
            pool.wait_idle()  # every outcome is in the inbox (callbacks have returned)
            self.barrier(task_id)  # ... and handled
            if len(pool.submitted) == n:
                return
        raise AssertionError("the dispatcher kept submitting jobs")

    def close(self) -> None:
        self.dispatcher.stop()
        for t in self._tokens:
            t.close()
        self.rec.close()
        self.client.close()
        self.bus.close()
        self.pool.close()


MakeRig = Callable[..., Rig]


@pytest.fixture
def make_rig() -> Iterator[MakeRig]:
    """Factory: ``make_rig(dispatcher_id="d1", queue_bound=64, pool=None, net=None, site=None)``.

    ``pool`` is a factory ``terrain -> PlannerPool`` (default ThreadPool with 2
    workers; ``HeldPool`` for one that holds jobs); ``net`` an existing session
    whose network to join.
    """
    made: list[Rig] = []

    def make(*, dispatcher_id: str = "d1", queue_bound: int = 64,
             pool: Callable[[Terrain], PlannerPool] | None = None,
             net: InMemoryBus | None = None, site: Site | None = None, **kwargs: Any) -> Rig:
        # a terrain object of its own (the same version): distance fields another test's
        # dispatcher built on the shared built-in object would answer its exact routes
        site = site or SITE
        site = dataclasses.replace(site, terrain=site.terrain.replace())
        bus = net.connect() if net is not None else InMemoryBus()
        client = bus.connect()
        rec = Recorder(client)
        planner_pool = (pool or (lambda t: ThreadPool(t, workers=2)))(site.terrain)
        dispatcher = Dispatcher(site=site, bus=bus, pool=planner_pool, keys=KEYS,
                                dispatcher_id=dispatcher_id, cache=RouteCache(1000),
                                metrics=DispatcherMetrics(dispatcher_id, process_metrics=False),
                                queue_bound=queue_bound, metrics_interval_s=0.2, **kwargs)
        dispatcher.start()
        rig = Rig(dispatcher, bus, client, rec, planner_pool)
        made.append(rig)
        return rig

    yield make
    for rig in reversed(made):
        rig.close()


@pytest.fixture
def rig(make_rig: MakeRig) -> Rig:
    return make_rig()


def assert_matches(route: Route, expected: PlanResult) -> None:
    """A published route is the oracle's route: same waypoints, cost, ETA and terrain version."""
    assert [tuple(p) for p in route.waypoints] == list(expected.waypoints)
    assert route.cost == pytest.approx(expected.cost, rel=1e-9)
    assert route.eta_s == pytest.approx(expected.planned_eta_s, rel=1e-9)
    assert route.cruise_eta_s == pytest.approx(expected.eta_s, rel=1e-9)
    assert route.length_m == pytest.approx(expected.length_m, rel=1e-9)
    assert route.terrain_version == expected.terrain_version


def first_blocked() -> Cell:
    r, c = np.argwhere(np.asarray(SITE.terrain.blocked))[0]
    return int(c), int(r)


# =========================================================================== route requests
def test_route_request_is_the_planners_route_and_a_repeat_comes_from_the_cache(rig: Rig) -> None:
    expected = oracle("park", "shovel-1")
    first = rig.route(route_request("park", "shovel-1", "r1"))
    assert_matches(first, expected)
    assert (first.request_id, first.route_id, first.revision) == ("r1", "rq-r1", 1)
    assert first.cache_hit is False and first.header.sender == "d1"

    again = rig.route(route_request("park", "shovel-1", "r2"))
    assert again.cache_hit is True
    assert again.cost == first.cost and again.waypoints == first.waypoints
    assert (again.request_id, again.route_id) == ("r2", "rq-r2")
    assert again.header.seq > first.header.seq
    # one search in all: the repeat expanded nothing new
    m = rig.rec.wait_metrics(lambda m: m.cache_hits == 1, "one cache hit")
    assert (m.cache_misses, m.nodes_expanded, m.plan_ms.count) == (1, expected.nodes_expanded, 1)
    assert m.requests.get("route:ok") == 2


def test_the_three_point_forms_name_the_same_cell(rig: Rig) -> None:
    c, r = LOC["park"]
    x, y, _ = SITE.terrain.world(c, r)
    by_name = rig.route(route_request("park", "crusher", "r1"))
    by_cell = rig.route(route_request({"cell": [c, r]}, "crusher", "r2"))
    by_xy = rig.route(route_request({"x": x + 1.4, "y": y - 1.4}, "crusher", "r3"))  # snapped
    assert by_name.cache_hit is False and by_cell.cache_hit and by_xy.cache_hit
    assert by_name.waypoints == by_cell.waypoints == by_xy.waypoints
    assert_matches(by_name, oracle("park", "crusher"))


def test_request_options_and_profiles_reach_the_planner(rig: Rig) -> None:
    exact = rig.route(route_request("shovel-2", "crusher", "r1", algorithm="exact"))
    default = rig.route(route_request("shovel-2", "crusher", "r2"))
    empty = rig.route(route_request("shovel-2", "crusher", "r3", profile="empty"))
    want_exact, want_default = (oracle("shovel-2", "crusher", algorithm="exact"),
                                oracle("shovel-2", "crusher"))
    assert_matches(exact, want_exact)
    assert_matches(default, want_default)
    assert_matches(empty, oracle("shovel-2", "crusher", "empty"))
    assert exact.optimal and exact.algorithm == "exact" and default.algorithm == "improved"
    # exact is optimal on the grid: its search's cost (a drivable polyline's cost is not)
    assert want_exact.drivable and want_default.search_cost is not None
    assert want_exact.search_cost <= want_default.search_cost * (1 + 1e-12)
    assert not (exact.cache_hit or default.cache_hit or empty.cache_hit)  # distinct keys
    assert empty.profile == "empty" and default.profile == "loaded"


_B = first_blocked()
_GOOD = route_request("park", "crusher", "ok")
BAD_ROUTE_REQUESTS: list[tuple[str, dict[str, Any] | bytes, ErrorCode]] = [
    ("not json", b"this is not json", ErrorCode.BAD_REQUEST),
    ("not utf-8", b"\xff\xfe\x00", ErrorCode.BAD_REQUEST),
    ("empty", b"", ErrorCode.BAD_REQUEST),
    ("json array", b"[1, 2]", ErrorCode.BAD_REQUEST),
    ("wrong type", {**_GOOD, "request_id": 7}, ErrorCode.BAD_REQUEST),
    ("wrong point type", {**_GOOD, "start": {"cell": "park"}}, ErrorCode.BAD_REQUEST),
    ("unknown field", {**_GOOD, "colour": "red"}, ErrorCode.BAD_REQUEST),
    ("unknown point field", {**_GOOD, "goal": {"location": "crusher", "z": 1}},
     ErrorCode.BAD_REQUEST),
    ("two point forms", {**_GOOD, "goal": {"location": "crusher", "x": 1.0, "y": 2.0}},
     ErrorCode.BAD_REQUEST),
    ("x without y", {**_GOOD, "goal": {"x": 1.0}}, ErrorCode.BAD_REQUEST),
    ("missing goal", {"request_id": "r", "start": loc("park")}, ErrorCode.BAD_REQUEST),
    ("schema version", {**_GOOD, "schema_version": 2}, ErrorCode.BAD_REQUEST),
    ("zero budget", {**_GOOD, "max_expansions": 0}, ErrorCode.BAD_REQUEST),
    ("negative budget", {**_GOOD, "max_expansions": -5}, ErrorCode.BAD_REQUEST),
    ("alpha above 1", {**_GOOD, "alpha": 1.5}, ErrorCode.BAD_REQUEST),
    ("unknown algorithm", {**_GOOD, "algorithm": "dijkstra"}, ErrorCode.BAD_REQUEST),
    ("alpha with exact", {**_GOOD, "algorithm": "exact", "alpha": 0.5}, ErrorCode.BAD_REQUEST),
    ("unknown profile", {**_GOOD, "profile": "hovercraft"}, ErrorCode.BAD_REQUEST),
    *[(f"id with {ch}", {**_GOOD, "request_id": f"r{ch}1"}, ErrorCode.BAD_REQUEST)
      for ch in "/*$#?"],
    ("location with /", {**_GOOD, "goal": loc("crusher/1")}, ErrorCode.BAD_REQUEST),
    ("unknown location", {**_GOOD, "goal": loc("nowhere")}, ErrorCode.UNKNOWN_LOCATION),
    ("cell off the map", {**_GOOD, "goal": {"cell": [SITE.terrain.cols, 0]}},
     ErrorCode.OUT_OF_BOUNDS),
    ("negative cell", {**_GOOD, "start": {"cell": [-1, 5]}}, ErrorCode.OUT_OF_BOUNDS),
    ("x, y off the map", {**_GOOD, "start": {"x": -1000.0, "y": 10.0}}, ErrorCode.OUT_OF_BOUNDS),
    ("start blocked", {**_GOOD, "start": {"cell": list(_B)}}, ErrorCode.START_BLOCKED),
    ("goal blocked", {**_GOOD, "goal": {"cell": list(_B)}}, ErrorCode.GOAL_BLOCKED),
    ("budget of one", route_request("park", "shovel-1", "r", max_expansions=1), ErrorCode.TIMEOUT),
]


@pytest.mark.parametrize(("payload", "code"), [(p, c) for _, p, c in BAD_ROUTE_REQUESTS],
                         ids=[name for name, _, _ in BAD_ROUTE_REQUESTS])
def test_bad_route_request_gets_its_error_is_counted_and_service_goes_on(
        rig: Rig, payload: dict[str, Any] | bytes, code: ErrorCode) -> None:
    err = rig.error(payload)
    assert err.code == code, err
    assert err.message
    if code in (ErrorCode.UNKNOWN_LOCATION, ErrorCode.OUT_OF_BOUNDS, ErrorCode.START_BLOCKED,
                ErrorCode.GOAL_BLOCKED):
        assert err.field in ("start", "goal")
    good = rig.route(_GOOD)
    assert_matches(good, oracle("park", "crusher"))
    m = rig.rec.wait_metrics(lambda m: m.requests.get("route:ok") == 1, "the good request")
    assert m.errors == {code.value: 1}
    assert m.requests == {"route:ok": 1, f"route:{code.value}": 1}
    assert m.e2e_ms.count == 2


def test_the_search_budget_is_the_sites_unless_asked_and_the_server_cap_clamps_it(
        make_rig: MakeRig) -> None:
    needs = oracle("park", "shovel-1").nodes_expanded  # what the default search expands
    assert SITE.planner.max_expansions is None
    assert SITE.planner.expansion_budget(SITE.terrain.shape) == MIN_EXPANSION_BUDGET > needs
    assert PlannerDefaults().expansion_budget((2000, 2000)) == 2 * 2000 * 2000
    tight = dataclasses.replace(SITE, planner=PlannerDefaults(max_expansions=needs // 2))
    site_rig = make_rig(site=tight)
    err = site_rig.error(route_request("park", "shovel-1", "r1"))
    assert err.code == ErrorCode.TIMEOUT and f"budget of {needs // 2} expansions" in err.message
    assert_matches(site_rig.route(route_request("park", "shovel-1", "r2", max_expansions=needs)),
                   oracle("park", "shovel-1"))  # a request may ask for more than the default
    capped = make_rig(dispatcher_id="d2", max_expansions_cap=needs // 2)
    err = capped.error(route_request("park", "shovel-1", "r3", max_expansions=needs))
    assert err.code == ErrorCode.TIMEOUT and f"budget of {needs // 2} expansions" in err.message


def test_unreachable_after_an_update_walls_off_a_location(rig: Rig) -> None:
    c, r = LOC["shovel-3"]
    ring = [(c - 4, r - 4, c + 4, r - 3), (c - 4, r + 3, c + 4, r + 4),
            (c - 4, r - 4, c - 3, r + 4), (c + 3, r - 4, c + 4, r + 4)]
    update = block("wall", *ring)
    walled = edited(update)
    assert rig.route(route_request("park", "shovel-3", "before")).cache_hit is False
    rig.update_terrain(update)
    rig.wait_terrain(walled.version)

    err = rig.error(route_request("park", "shovel-3", "after"))
    assert err.code == ErrorCode.UNREACHABLE, err
    assert rig.error(route_request({"cell": [c + 1, r]}, "crusher", "out")).code == \
        ErrorCode.UNREACHABLE
    # elsewhere the new terrain is served
    other = rig.route(route_request("park", "shovel-1", "other"))
    assert_matches(other, oracle("park", "shovel-1", terrain=walled))
    # and a haul task to the walled-off shovel fails with the same code
    rig.put_task("t1", origin="shovel-3", truck_id="truck-1")
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.UNREACHABLE


def _run_concurrently(rig: Rig, payloads: list[dict[str, Any]]) -> queue.Queue[Any]:
    """Send each request from its own thread at once; answers (or exceptions) arrive on a queue."""
    answers: queue.Queue[Any] = queue.Queue()
    start = threading.Barrier(len(payloads), timeout=TIMEOUT)

    def one(p: dict[str, Any]) -> None:
        try:
            start.wait()
            answers.put((p["request_id"], rig.request(p, timeout=3 * TIMEOUT)))
        except Exception as exc:  # an assertion in a thread: hand it to the test
            answers.put(exc)

    for p in payloads:
        threading.Thread(target=one, args=(p,), daemon=True).start()
    return answers


def _distinct_requests(n: int) -> list[dict[str, Any]]:
    names = sorted(LOC)
    pairs = [(a, b) for a in names for b in names if a != b]
    assert len(pairs) >= n
    return [route_request(a, b, f"q{i}") for i, (a, b) in enumerate(pairs[:n])]


def test_past_the_queue_bound_requests_are_refused_overloaded_and_none_is_lost(
        make_rig: MakeRig) -> None:
    bound, n = 3, 12
    rig = make_rig(queue_bound=bound, pool=HeldPool)
    pool = rig.held
    answers = _run_concurrently(rig, _distinct_requests(n))
    got: dict[str, Route | Error] = {}
    for _ in range(n - bound):  # the refusals come while the admitted ones are held
        item = answers.get(timeout=TIMEOUT)
        assert not isinstance(item, Exception), item
        got[item[0]] = item[1]
    assert len(pool.wait_held(bound)) == bound and pool.in_flight() == bound
    assert all(isinstance(a, Error) and a.code == ErrorCode.OVERLOADED for a in got.values())
    pool.release()
    for _ in range(bound):
        item = answers.get(timeout=TIMEOUT)
        assert not isinstance(item, Exception), item
        got[item[0]] = item[1]
    assert answers.empty() and len(got) == n  # exactly one answer each
    routes = {rid: a for rid, a in got.items() if isinstance(a, Route)}
    assert len(routes) == bound and all(r.request_id == rid for rid, r in routes.items())
    m = rig.rec.wait_metrics(lambda m: m.requests.get("route:ok") == bound, "the routes")
    assert m.errors == {"overloaded": n - bound}


def test_concurrent_requests_on_a_thread_pool_each_get_one_answer(make_rig: MakeRig) -> None:
    n = 24
    rig = make_rig(queue_bound=2)
    answers = _run_concurrently(rig, _distinct_requests(n))
    got: dict[str, Route | Error] = {}
    for _ in range(n):
        item = answers.get(timeout=3 * TIMEOUT)
        assert not isinstance(item, Exception), item
        got[item[0]] = item[1]
    assert len(got) == n
    kinds = {rid: (a.code if isinstance(a, Error) else "route") for rid, a in got.items()}
    assert set(kinds.values()) <= {"route", ErrorCode.OVERLOADED}, kinds
    ok = sum(k == "route" for k in kinds.values())
    assert ok >= 1  # the first request always fits
    m = rig.rec.wait_metrics(lambda m: sum(m.requests.values()) == n, f"{n} requests")
    assert m.requests.get("route:ok", 0) == ok
    assert m.errors.get("overloaded", 0) == n - ok


# ============================================================================ haul tasks
def test_named_task_goes_accepted_planned_assigned_in_progress_done(rig: Rig) -> None:
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    assigned = rig.rec.wait_status("t1", "assigned")
    statuses = rig.rec.statuses("t1")
    assert [s.status for s in statuses] == ["accepted", "planned", "assigned"]
    assert {s.header.sender for s in statuses} == {"d1"}
    assert [s.header.seq for s in statuses] == sorted(s.header.seq for s in statuses)

    to_origin = rig.rec.wait_route("t1.to_origin", truck_id="truck-1")
    haul = rig.rec.wait_route("t1.haul", truck_id="truck-1")
    # the truck has not reported: it starts from its start location (park)
    assert_matches(to_origin, oracle("park", "shovel-1", "empty"))
    assert_matches(haul, oracle("shovel-1", "crusher", "loaded"))
    for r, leg in ((to_origin, "to_origin"), (haul, "haul")):
        assert (r.task_id, r.truck_id, r.leg, r.revision) == ("t1", "truck-1", leg, 1)
    assert assigned.truck_id == "truck-1"
    assert set(assigned.route_ids) == {"t1.to_origin", "t1.haul"}
    assert assigned.eta_s == pytest.approx(to_origin.eta_s + haul.eta_s)
    assert statuses[1].eta_s == assigned.eta_s

    # an idle report naming the task does not start it
    rig.report("truck-1", "park", "idle", task_id="t1")
    assert rig.barrier("t1").status == "assigned"
    # a moving report does
    rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin", revision=1)
    rig.rec.wait_status("t1", "in_progress")
    rig.trip(to_origin)
    assert rig.barrier("t1").status == "in_progress"  # the first leg does not end the task
    rig.trip(haul)  # at the dump, still loaded: not done yet
    rig.report("truck-1", "crusher", "queued", task_id="t1", loaded=True)
    rig.report("truck-1", "crusher", "dumping", task_id="t1", loaded=True)
    assert rig.barrier("t1").status == "in_progress"
    rig.report("truck-1", "crusher", "idle")  # dumped: empty, idle, no task
    done = rig.rec.wait_status("t1", "done")
    assert done.truck_id == "truck-1"
    assert rig.rec.states("t1") == ["accepted", "planned", "assigned", "assigned",  # barrier
                                    "in_progress", "in_progress", "in_progress", "done"]

    # the truck is free again; its next task starts where it last reported (the crusher)
    rig.put_task("t2", "shovel-2", "dump-1", truck_id="truck-1")
    rig.rec.wait_status("t2", "assigned")
    assert_matches(rig.rec.wait_route("t2.to_origin"), oracle("crusher", "shovel-2", "empty"))
    assert_matches(rig.rec.wait_route("t2.haul"), oracle("shovel-2", "dump-1", "loaded"))


def test_legs_asking_for_one_route_share_one_plan_and_later_ones_come_from_the_cache(
        make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool)
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")  # both trucks start at park
    rig.put_task("t2", "shovel-1", "crusher", truck_id="truck-2")
    rig.barrier("t2")  # both tasks handled: every leg has asked for its route
    jobs = rig.held.wait_held(2)
    assert len(rig.held.submitted) == 2  # park -> shovel-1 empty, shovel-1 -> crusher loaded
    assert {(j.start, j.goal) for j in jobs} == {(LOC["park"], LOC["shovel-1"]),
                                                 (LOC["shovel-1"], LOC["crusher"])}
    rig.held.pass_through()
    for t in ("t1", "t2"):
        rig.rec.wait_status(t, "assigned")
    rig.put_task("t3", "shovel-1", "crusher", truck_id="truck-3")
    rig.rec.wait_status("t3", "assigned")
    assert len(rig.held.submitted) == 2  # t3's legs came from the cache
    for leg, want in (("to_origin", oracle("park", "shovel-1", "empty")),
                      ("haul", oracle("shovel-1", "crusher", "loaded"))):
        routes = [rig.rec.wait_route(f"{t}.{leg}") for t in ("t1", "t2", "t3")]
        for r in routes:
            assert_matches(r, want)
        assert [r.cache_hit for r in routes] == [False, True, True]
        assert len({r.truck_id for r in routes}) == 3


def test_to_origin_starts_at_the_trucks_reported_position(rig: Rig) -> None:
    rig.report("truck-4", "shovel-3", "idle")
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-4")
    rig.rec.wait_status("t1", "assigned")
    to_origin = rig.rec.wait_route("t1.to_origin", truck_id="truck-4")
    assert route_cells(to_origin)[0] == LOC["shovel-3"]
    assert_matches(to_origin, oracle("shovel-3", "shovel-1", "empty"))


def test_a_state_of_another_truck_naming_the_task_does_not_start_it(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.report("truck-2", "park", "hauling", task_id="t1", route_id="t1.haul", revision=1)
    assert rig.barrier("t1").status == "assigned"


def test_unnamed_task_goes_to_the_alive_idle_truck_with_the_smallest_eta(rig: Rig) -> None:
    origin = "shovel-1"
    where: dict[str, Point] = {"truck-1": "park", "truck-2": "crusher", "truck-3": "shovel-3",
                               "truck-4": "shovel-2", "truck-5": "dump-1"}
    for truck, at in where.items():
        rig.alive(truck)
        if truck != "truck-1":  # truck-1 has not reported: it is at its start, park
            rig.report(truck, at, "idle")
    rig.report("truck-6", origin, "idle")  # right at the origin, but never alive
    rig.put_task("t1", origin, "crusher")

    etas = {t: oracle(at, origin, "empty").eta_s for t, at in where.items()}
    best = min(etas, key=lambda t: etas[t])
    assert sorted(etas.values())[0] < sorted(etas.values())[1], "the oracle needs a clear winner"
    assigned = rig.rec.wait_status("t1", "assigned")
    assert assigned.truck_id == best
    assert_matches(rig.rec.wait_route("t1.to_origin", truck_id=best),
                   oracle(where[best], origin, "empty"))
    # the next unnamed task goes to the best of the others
    rig.put_task("t2", origin, "dump-1")
    etas.pop(best)
    assert rig.rec.wait_status("t2", "assigned").truck_id == min(etas, key=lambda t: etas[t])


def test_unnamed_task_waits_for_a_truck_to_come_alive(rig: Rig) -> None:
    rig.put_task("t1")
    assert rig.barrier("t1").status == "accepted"
    rig.report("truck-7", "shovel-2", "idle")
    rig.alive("truck-7")
    assert rig.rec.wait_status("t1", "assigned").truck_id == "truck-7"
    assert_matches(rig.rec.wait_route("t1.to_origin"), oracle("shovel-2", "shovel-1", "empty"))


def test_a_repeat_with_the_same_content_is_not_planned_twice(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1", payload_t=200.0)
    rig.rec.wait_status("t1", "assigned")
    n_statuses = len(rig.rec.statuses("t1"))
    # same content, another header: a harmless repeat
    repeat = {**haul_task("t1", truck_id="truck-1", payload_t=200.0),
              "header": rig.header("client").model_dump(mode="json")}
    rig.put_raw_task("t1", repeat)
    again = rig.rec.wait_n_statuses("t1", n_statuses + 1)[-1]
    assert again.status == "assigned" and again.truck_id == "truck-1"
    # a later task's routes come after anything a repeat could have caused
    rig.put_task("t2", truck_id="truck-2")
    rig.rec.wait_status("t2", "assigned")
    # planned once: a repeat sends the same routes again (the sender may have missed them)
    assert sorted({(r.route_id, r.revision) for r in rig.rec.routes()}) == [
        ("t1.haul", 1), ("t1.to_origin", 1), ("t2.haul", 1), ("t2.to_origin", 1)]
    assert len({(r.route_id, r.waypoints) for r in rig.rec.routes()}) == 4
    m = rig.rec.wait_metrics(lambda m: m.requests.get("task:accepted") == 2, "two tasks")
    assert m.requests.get("task:repeat") == 1 and m.errors == {}


def test_a_repeat_with_other_content_is_refused_and_the_original_stands(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    n = len(rig.rec.statuses("t1"))
    rig.put_task("t1", destination="dump-1", truck_id="truck-1")
    (original,) = rig.rec.wait_n_statuses("t1", n + 1)[n:]
    # refused on its own key: the task's status key carries only the original's statuses
    refused = rig.rec.wait(lambda: rig.rec.messages(KEYS.task_refused("t1"), TaskStatus),
                           "the refusal")[0]
    assert refused.status == "failed" and refused.error is not None
    assert refused.error.code == ErrorCode.CONFLICT and refused.error.field == "task_id"
    assert original.status == "assigned" and original.truck_id == "truck-1"
    assert [s.status for s in rig.rec.statuses("t1")] == ["accepted", "planned", "assigned",
                                                          "assigned"]
    assert {(r.route_id, r.revision) for r in rig.rec.routes()} == {
        ("t1.to_origin", 1), ("t1.haul", 1)}  # the original's, sent again with its status
    # still the original: the haul goes to the crusher
    haul = rig.rec.wait_route("t1.haul")
    assert route_cells(haul)[-1] == LOC["crusher"]


def test_an_offline_truck_gets_no_new_tasks(rig: Rig) -> None:
    token = rig.alive("truck-2")
    rig.report("truck-2", "shovel-1", "idle")  # it would be the best truck for shovel-1
    rig.alive("truck-3")
    rig.report("truck-3", "crusher", "idle")
    token.close()
    rig.put_task("t1", truck_id="truck-2")
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.CONFLICT
    assert "offline" in failed.error.message
    rig.put_task("t2")
    assert rig.rec.wait_status("t2", "assigned").truck_id == "truck-3"
    # back alive, it takes tasks again
    rig.alive("truck-2")
    rig.put_task("t3", truck_id="truck-2")
    assert rig.rec.wait_status("t3", "assigned").truck_id == "truck-2"


def test_a_busy_truck_named_again_is_a_conflict(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.put_task("t2", "shovel-2", "dump-1", truck_id="truck-1")
    failed = rig.rec.wait_status("t2", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.CONFLICT
    assert rig.rec.states("t1")[-1] == "assigned"


_GOOD_TASK = haul_task("t1", truck_id="truck-1")
BAD_TASKS: list[tuple[str, dict[str, Any] | bytes, ErrorCode]] = [
    ("not json", b"{not json", ErrorCode.BAD_REQUEST),
    ("not utf-8", b"\xff\xfe\x00", ErrorCode.BAD_REQUEST),
    ("wrong type", {**_GOOD_TASK, "priority": "high"}, ErrorCode.BAD_REQUEST),
    ("wrong point type", {**_GOOD_TASK, "origin": {"x": "east", "y": 1}}, ErrorCode.BAD_REQUEST),
    ("unknown field", {**_GOOD_TASK, "deadline": "soon"}, ErrorCode.BAD_REQUEST),
    ("negative payload", {**_GOOD_TASK, "payload_t": -5.0}, ErrorCode.BAD_REQUEST),
    ("priority over 100", {**_GOOD_TASK, "priority": 101}, ErrorCode.BAD_REQUEST),
    ("other task id", {**_GOOD_TASK, "task_id": "t2"}, ErrorCode.BAD_REQUEST),
    *[(f"task id with {ch}", {**_GOOD_TASK, "task_id": f"t{ch}1"}, ErrorCode.BAD_REQUEST)
      for ch in "/*$#?"],
    ("truck id with /", {**_GOOD_TASK, "truck_id": "truck/1"}, ErrorCode.BAD_REQUEST),
    ("unknown truck", {**_GOOD_TASK, "truck_id": "truck-99"}, ErrorCode.BAD_REQUEST),
    ("unknown location", {**_GOOD_TASK, "origin": loc("nowhere")}, ErrorCode.UNKNOWN_LOCATION),
    ("cell off the map", {**_GOOD_TASK, "destination": {"cell": [0, SITE.terrain.rows]}},
     ErrorCode.OUT_OF_BOUNDS),
    ("x, y off the map", {**_GOOD_TASK, "destination": {"x": 1e6, "y": 0.0}},
     ErrorCode.OUT_OF_BOUNDS),
    ("destination blocked", {**_GOOD_TASK, "destination": {"cell": list(_B)}},
     ErrorCode.GOAL_BLOCKED),
]


@pytest.mark.parametrize(("payload", "code"), [(p, c) for _, p, c in BAD_TASKS],
                         ids=[name for name, _, _ in BAD_TASKS])
def test_bad_task_fails_with_its_code_is_counted_and_service_goes_on(
        rig: Rig, payload: dict[str, Any] | bytes, code: ErrorCode) -> None:
    rig.put_raw_task("t1", payload)
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == code, failed.error
    assert failed.header.sender == "d1"
    rig.put_task("t9", truck_id="truck-2")
    rig.rec.wait_status("t9", "assigned")
    m = rig.rec.wait_metrics(lambda m: m.routes_published == 2, "the good task's routes")
    assert m.errors == {code.value: 1}
    assert m.requests.get(f"task:{code.value}") == 1
    assert rig.rec.states("t1")[-1] == "failed"
    assert [r.route_id for r in rig.rec.routes()] in (["t9.to_origin", "t9.haul"],
                                                      ["t9.haul", "t9.to_origin"])
    # the truck of a failed task stays free
    rig.put_task("t8", "shovel-2", "dump-1", truck_id="truck-1")
    rig.rec.wait_status("t8", "assigned")


@pytest.mark.parametrize("key_id", ["t$1", "t#1", "t?1", "*"])
def test_a_task_on_a_key_that_is_no_id_is_counted_as_bad_request(rig: Rig, key_id: str) -> None:
    rig.put_raw_task(key_id, haul_task("t1", truck_id="truck-1"))
    rig.put_task("t9", truck_id="truck-2")
    rig.rec.wait_status("t9", "assigned")
    m = rig.rec.wait_metrics(lambda m: m.requests.get("task:accepted") == 1, "the good task")
    assert m.errors == {"bad_request": 1}
    assert m.requests.get("task:bad_request") == 1
    assert rig.rec.statuses("t1") == []


def test_bad_truck_reports_and_updates_are_counted_and_ignored(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.client.put(KEYS.truck_state("truck-1"), b"not json")
    rig.client.put(KEYS.truck_trip("truck-1"), b'{"truck_id": "truck-1"}')
    rig.update_terrain({"update_id": "u1", "ops": []})
    rig.update_terrain(block("u2", (10_000, 10_000, 10_001, 10_001)))  # entirely off the grid
    assert rig.barrier("t1").status == "assigned"
    m = rig.rec.wait_metrics(lambda m: sum(m.errors.values()) == 4, "four errors")
    assert m.errors == {"bad_request": 3, "out_of_bounds": 1}
    assert m.terrain_version == SITE.terrain.version


# ========================================================================= terrain updates
def test_a_block_across_a_planned_route_sends_a_new_revision_that_avoids_it(rig: Rig) -> None:
    rig.put_task("t1", "crusher", "shovel-1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    to_origin = rig.rec.wait_route("t1.to_origin")
    haul = rig.rec.wait_route("t1.haul")
    rect = block_across(route_cells(haul), avoid=(tuple(route_cells(to_origin)),))
    update = block("slide", rect)
    new = edited(update)
    rig.update_terrain(update)

    rev2 = rig.rec.wait_route("t1.haul", revision=2, truck_id="truck-1")
    assert rev2.terrain_version == new.version != haul.terrain_version
    cells = route_cells(rev2)
    assert not set(cells) & rect_cells(rect)
    assert not any(new.blocked[r, c] for c, r in cells)
    assert_matches(rev2, oracle("crusher", "shovel-1", "loaded", terrain=new))
    assert (rev2.task_id, rev2.leg, rev2.truck_id) == ("t1", "haul", "truck-1")
    assert rev2.cost >= haul.cost * (1 - 1e-12)  # a block never makes a route cheaper
    # the leg the block does not touch is not re-sent (checked after a later task's routes)
    rig.put_task("t2", truck_id="truck-2")
    rig.rec.wait_status("t2", "assigned")
    assert [r.revision for r in rig.rec.routes() if r.route_id == "t1.to_origin"] == [1]
    assert rig.rec.states("t1")[-1] == "assigned"


def test_a_truck_on_its_haul_is_replanned_from_where_it_is(rig: Rig) -> None:
    rig.put_task("t1", "crusher", "shovel-1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    haul = route_cells(rig.rec.wait_route("t1.haul"))
    rect = block_across(haul)
    first_touched = next(i for i, c in enumerate(haul) if chebyshev([c], rect) <= 2)
    behind = haul[max(1, first_touched - 5)]  # on the haul, before the block
    rig.report("truck-1", behind, "hauling", task_id="t1", route_id="t1.haul", revision=1,
               loaded=True)
    update = block("slide", rect)
    rig.update_terrain(update)
    rev2 = rig.rec.wait_route("t1.haul", revision=2)
    assert route_cells(rev2)[0] == behind
    assert_matches(rev2, oracle(behind, "shovel-1", "loaded", terrain=edited(update)))


def test_cached_routes_crossing_a_block_are_dropped_and_others_kept(rig: Rig) -> None:
    crossing = rig.route(route_request("park", "shovel-1", "a1"))
    far = rig.route(route_request("crusher", "dump-1", "b1"))
    rect = block_across(route_cells(crossing), avoid=(tuple(route_cells(far)),))
    update = block("slide", rect)
    new = edited(update)
    rig.update_terrain(update)
    rig.wait_terrain(new.version)

    replanned = rig.route(route_request("park", "shovel-1", "a2"))
    assert replanned.cache_hit is False
    assert not set(route_cells(replanned)) & rect_cells(rect)
    assert_matches(replanned, oracle("park", "shovel-1", terrain=new))
    kept = rig.route(route_request("crusher", "dump-1", "b2"))
    assert kept.cache_hit is True
    assert kept.waypoints == far.waypoints and kept.cost == far.cost
    assert kept.terrain_version == new.version  # served for the current terrain
    assert_matches(kept, oracle("crusher", "dump-1", terrain=new))


def test_an_update_far_from_every_route_keeps_the_cache(make_rig: MakeRig) -> None:
    rig = make_rig(site=OPEN)  # cache mechanics: the demo's corners are off-limits off-road
    first = rig.route(route_request("park", "crusher", "a1"))
    cells = route_cells(first)
    rows, cols = OPEN.terrain.shape
    corners = [(0, 0, 2, 2), (cols - 3, 0, cols - 1, 2), (0, rows - 3, 2, rows - 1),
               (cols - 3, rows - 3, cols - 1, rows - 1)]
    rect = max(corners, key=lambda r: chebyshev(cells, r))
    assert chebyshev(cells, rect) > 2
    update = block("far", rect)
    new = edited(update, OPEN.terrain)
    assert new.version != OPEN.terrain.version  # the corner was open: a new version
    rig.update_terrain(update)
    rig.wait_terrain(new.version)
    again = rig.route(route_request("park", "crusher", "a2"))
    assert again.cache_hit is True and again.waypoints == first.waypoints
    assert again.terrain_version == new.version
    m = rig.rec.wait_metrics(lambda m: m.cache_hits == 1, "the hit after the update")
    assert m.cache_misses == 1 and m.requests.get("terrain:applied") == 1


# ======================================================================== distance fields
def fields_pool(terrain: Terrain) -> ThreadPool:
    return ThreadPool(terrain, workers=2, fields=site_fields(SITE))


def wait_fields(rig: Rig) -> None:
    assert rig.pool.fields is not None and rig.pool.fields.wait(TIMEOUT), "fields not built"


def test_exact_routes_to_named_places_come_from_fields_and_others_carry_the_optimum(
        make_rig: MakeRig) -> None:
    rig = make_rig(pool=fields_pool)
    wait_fields(rig)
    status = rig.pool.fields.status() if rig.pool.fields else None
    # the roads' speed caps make loaded and empty two field kinds (their level speeds differ)
    kinds = field_kinds(SITE.profiles.values(), SITE.terrain)
    assert [k.name for k in kinds] == ["loaded", "empty"]
    kept = (len(LOC) + SITE.planner.landmarks) * len(kinds)
    assert status is not None and status.ready == kept and status.pending == 0
    exact = oracle("park", "crusher", algorithm="exact")
    got = rig.route(route_request("park", "crusher", "e1", algorithm="exact"))
    assert got.method == "field" and got.nodes_expanded == 0 and got.optimal
    assert got.cost == pytest.approx(exact.cost, rel=1e-9)
    # the optimum is the grid's (a drivable route's cost is its polyline's, search_cost its grid
    # path's): the field's route is the exact search's grid path
    assert exact.drivable and exact.search_cost is not None
    assert got.search_cost == pytest.approx(exact.search_cost, rel=1e-9)
    assert got.optimal_cost == pytest.approx(exact.search_cost, rel=1e-9) and got.gap_pct == 0.0
    # from a named place to any cell: the same field, read the other way
    cell = route_cells(got)[len(route_cells(got)) // 2]
    back = rig.route(route_request("crusher", {"cell": list(cell)}, "e2", algorithm="exact"))
    assert back.method == "field"
    assert back.cost == pytest.approx(oracle("crusher", cell, algorithm="exact").cost, rel=1e-9)
    # the paper's algorithm still searches, and says what it costs against the optimum
    improved = rig.route(route_request("park", "crusher", "i1"))
    searched = oracle("park", "crusher")
    assert improved.method == "search" and improved.algorithm == "improved"
    assert_matches(improved, searched)
    assert searched.search_cost is not None  # gap_pct: its grid path against the grid optimum
    assert improved.search_cost == pytest.approx(searched.search_cost, rel=1e-9)
    assert improved.optimal_cost == pytest.approx(exact.search_cost, rel=1e-9)
    assert improved.gap_pct == pytest.approx(
        (searched.search_cost - exact.search_cost) / exact.search_cost * 100, rel=1e-6)
    # neither endpoint named: exact by A* with the fields as landmarks
    a, b = cell, route_cells(improved)[3]
    free = rig.route(route_request({"cell": list(a)}, {"cell": list(b)}, "f1",
                                   algorithm="exact"))
    want = oracle(a, b, algorithm="exact")
    assert free.method == "landmarks" and free.optimal
    assert free.cost == pytest.approx(want.cost, rel=1e-9) and free.gap_pct == 0.0
    assert free.nodes_expanded <= want.nodes_expanded
    # ... and the paper's algorithm between them: no field knows the optimum
    unknown = rig.route(route_request({"cell": list(a)}, {"cell": list(b)}, "f2"))
    assert unknown.method == "search" and unknown.optimal_cost is None
    m = rig.rec.wait_metrics(lambda m: sum(m.plans.values()) == 5, "five plans counted")
    assert m.plans == {"field": 2, "search": 2, "landmarks": 1}
    assert m.fields_ready == kept and m.fields_pending == 0
    assert m.field_mb == pytest.approx(status.nbytes / 1e6)
    assert m.gap_pct is not None and m.gap_pct.count == 4
    text = rig.dispatcher.metrics.text().decode()
    assert 'pitdispatch_plans_total{dispatcher="d1",method="field"} 2.0' in text
    assert 'pitdispatch_route_gap_pct_count{dispatcher="d1"} 4.0' in text
    assert f'pitdispatch_fields{{dispatcher="d1",state="ready"}} {kept}.0' in text


def test_a_road_closed_is_avoided_at_once_and_never_read_from_an_older_field(
        make_rig: MakeRig) -> None:
    rig = make_rig(pool=fields_pool)
    wait_fields(rig)
    before = rig.route(route_request("park", "crusher", "b1", algorithm="exact"))
    assert before.method == "field"
    rect = block_across(route_cells(before))
    update = block("closed", rect)
    new = edited(update)
    rig.update_terrain(update)
    rig.wait_terrain(new.version)
    # asked at once: the new version's fields may still be building
    at_once = rig.route(route_request("park", "crusher", "b2", algorithm="exact"))
    want = oracle("park", "crusher", terrain=new, algorithm="exact")
    assert at_once.terrain_version == new.version
    assert not set(route_cells(at_once)) & rect_cells(rect)
    assert at_once.cost == pytest.approx(want.cost, rel=1e-9)
    assert want.cost > before.cost  # the block was on the only optimal route
    wait_fields(rig)
    later = rig.route(route_request("park", "crusher", "b3", algorithm="exact"))
    assert later.method == "field" and later.terrain_version == new.version
    assert later.cost == pytest.approx(want.cost, rel=1e-9)
    assert not set(route_cells(later)) & rect_cells(rect)


# ================================================================================ metrics
def test_metrics_are_published_periodically_and_count_what_happened(rig: Rig) -> None:
    first = rig.rec.wait(lambda: rig.rec.metrics()[:1], "a first metrics message")[0]
    assert first.dispatcher_id == "d1" and first.header.sender == "d1" and first.workers == 2
    assert first.terrain_version == SITE.terrain.version
    rig.alive("truck-5")
    rig.route(route_request("park", "shovel-2", "r1"))
    rig.route(route_request("park", "shovel-2", "r2"))
    rig.error(b"nope")
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    m = rig.rec.wait_metrics(lambda m: m.routes_published == 2 and m.trucks_alive == 1,
                             "the task's routes and one truck alive")
    expected_nodes = sum(r.nodes_expanded for r in (
        oracle("park", "shovel-2"), oracle("park", "shovel-1", "empty"),
        oracle("shovel-1", "crusher")))
    assert m.requests == {"route:ok": 2, "route:bad_request": 1, "task:accepted": 1}
    assert m.errors == {"bad_request": 1}
    assert (m.cache_hits, m.cache_misses) == (1, 1)
    assert m.nodes_expanded == expected_nodes and m.plan_ms.count == 3
    assert m.e2e_ms.count == 3 and m.e2e_ms.p50 <= m.e2e_ms.p95 <= m.e2e_ms.p99
    assert (m.tasks_active, m.queue_depth) == (1, 0)
    history = rig.rec.metrics()
    assert len(history) >= 2
    assert all(a.header.seq < b.header.seq and a.uptime_s <= b.uptime_s
               for a, b in itertools.pairwise(history))


# ======================================================================== two dispatchers
def _owner(task_id: str, alive: tuple[str, ...] = ("d1", "d2")) -> str:
    """The documented self-selection: index crc32(id) % n of the sorted alive ids (every
    demo dispatcher owns some of the 12 trucks, so unnamed tasks use the same rule)."""
    ids = sorted(alive)
    return ids[zlib.crc32(task_id.encode()) % len(ids)]


def _truck_owner(task: str, truck_id: str | None) -> str:
    """Who handles a task: the truck's owner when it names one, else the task's."""
    return _owner(truck_id) if truck_id is not None else _owner(task)


def test_two_dispatchers_split_route_requests_each_answered_once(make_rig: MakeRig) -> None:
    a = make_rig(dispatcher_id="d1")
    b = make_rig(dispatcher_id="d2", net=a.bus)
    for rig in (a, b):  # each has handled the other's token
        poll(lambda rig=rig: rig.dispatcher.book.peers.alive == {"d1", "d2"}, "both alive")
    ids = [f"r{i}" for i in range(40)]
    answered = {rid: a.route(route_request("park", "shovel-1", rid)).header.sender
                for rid in ids}  # Rig.request asserts exactly one reply to each
    assert answered == {rid: sorted(("d1", "d2"))[zlib.crc32(rid.encode()) % 2]
                        for rid in ids}
    assert set(answered.values()) == {"d1", "d2"}  # the load splits
    assert a.error(b"{not json").code == ErrorCode.BAD_REQUEST  # once, from one of them
    b.close()
    again = a.route(route_request("park", "shovel-1", "after-d2"))  # d2 gone: d1 answers all
    assert again.header.sender == "d1"


def test_two_dispatchers_plan_each_task_exactly_once(make_rig: MakeRig) -> None:
    d1 = make_rig(dispatcher_id="d1")
    d2 = make_rig(dispatcher_id="d2", net=d1.bus)
    tasks = [f"t{i}" for i in range(1, 13)]
    assert {_owner(t) for t in tasks} == {"d1", "d2"}, "pick ids that both dispatchers own"
    for i, t in enumerate(tasks, start=1):
        d1.put_task(t, truck_id=f"truck-{i}")
    for t in tasks:
        d1.rec.wait_status(t, "assigned")
    routes = d1.rec.routes()
    rev1 = [r.route_id for r in routes if r.revision == 1]
    expected = sorted(f"{t}.{leg}" for t in tasks for leg in ("to_origin", "haul"))
    assert sorted(rev1) == expected  # exactly one put each
    truck_of = {t: f"truck-{i}" for i, t in enumerate(tasks, start=1)}
    assert {_owner(truck) for truck in truck_of.values()} == {"d1", "d2"}
    for t in tasks:
        senders = {s.header.sender for s in d1.rec.statuses(t)}
        assert senders == {_truck_owner(t, truck_of[t])}, (t, senders)
        assert {r.header.sender for r in routes if r.task_id == t} == {_owner(truck_of[t])}
    for rig in (d1, d2):
        assert rig.rec.wait_metrics(lambda m: m.routes_published > 0, "routes",
                                    rig.dispatcher.dispatcher_id)
    # d2 goes: d1 takes the tasks d2 would have owned
    d2.dispatcher.stop()
    d1.rec.wait_alive(KEYS.alive_dispatcher("d2"), False)
    later = [t for t in (f"u{i}" for i in range(1, 40)) if _owner(t) == "d2"][:3]
    assert len(later) == 3
    for t in later:
        d1.put_task(t, "shovel-2", "dump-1")  # unnamed; every truck is busy: they wait
    for t in later:
        d1.rec.wait_status(t, "accepted")
        assert {s.header.sender for s in d1.rec.statuses(t)} == {"d1"}, t


def test_two_dispatchers_plan_each_unnamed_task_once_on_their_own_trucks(
        make_rig: MakeRig) -> None:
    d1 = make_rig(dispatcher_id="d1")
    make_rig(dispatcher_id="d2", net=d1.bus)
    trucks = [f"truck-{i}" for i in range(1, 13)]
    for t in trucks:
        d1.alive(t)
    tasks = [f"t{i}" for i in range(1, 13)]
    own = {d: [t for t in trucks if _owner(t) == d] for d in ("d1", "d2")}
    mine = {d: [t for t in tasks if _owner(t) == d] for d in ("d1", "d2")}
    # each owner assigns its tasks, oldest first, to its own trucks; the rest wait
    assigned = {t for d in mine for t in mine[d][:len(own[d])]}
    waiting = [t for t in tasks if t not in assigned]
    assert waiting, "pick ids so that one dispatcher has more tasks than trucks"
    for t in tasks:
        d1.put_task(t)
    truck_of = {}
    for t in sorted(assigned):
        truck_of[t] = d1.rec.wait_status(t, "assigned").truck_id
        assert truck_of[t] in own[_owner(t)], (t, truck_of[t])
    assert len(set(truck_of.values())) == len(truck_of)  # no truck twice
    for t in waiting:
        assert d1.barrier(t).status == "accepted"
    rev1 = sorted(r.route_id for r in d1.rec.routes() if r.revision == 1)
    assert rev1 == sorted(f"{t}.{leg}" for t in assigned for leg in ("to_origin", "haul"))
    for t in tasks:
        assert {s.header.sender for s in d1.rec.statuses(t)} == {_owner(t)}
    # a truck of the waiting task's owner finishes: the waiting task gets it
    t_next = waiting[0]
    t_done = next(t for t in sorted(assigned) if _owner(t) == _owner(t_next))
    d1.trip(d1.rec.wait_route(f"{t_done}.haul"))
    d1.report(truck_of[t_done], "crusher", "idle")
    d1.rec.wait_status(t_done, "done")
    assert d1.rec.wait_status(t_next, "assigned").truck_id == truck_of[t_done]


def _truck_owned_by(owner: str) -> str:
    return next(f"truck-{i}" for i in range(1, 13) if _owner(f"truck-{i}") == owner)


def _task_owned_by(owner: str, prefix: str = "u") -> str:
    return next(t for t in (f"{prefix}{i}" for i in range(1, 99)) if _owner(t) == owner)


def test_a_truck_busy_for_a_departed_dispatcher_is_not_booked_again(make_rig: MakeRig) -> None:
    d1 = make_rig(dispatcher_id="d1")
    d2 = make_rig(dispatcher_id="d2", net=d1.bus)
    truck = _truck_owned_by("d2")
    d1.alive(truck)  # the only alive truck
    d1.put_task("t1", truck_id=truck)
    assert d1.rec.wait_status("t1", "assigned").header.sender == "d2"
    d1.report(truck, "park", "to_origin", task_id="t1", route_id="t1.to_origin", revision=1)
    d1.rec.wait_status("t1", "in_progress")
    d2.dispatcher.stop()
    d1.rec.wait_alive(KEYS.alive_dispatcher("d2"), False)
    # d1 owns every truck now; the truck's state says it is busy with t1
    u = _task_owned_by("d1")
    d1.put_task(u)
    assert d1.barrier(u).status == "accepted"
    d1.put_task("named", "shovel-2", "dump-1", truck_id=truck)
    failed = d1.rec.wait_status("named", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.CONFLICT
    assert "t1" in failed.error.message
    assert d1.barrier(u).status == "accepted"
    # the truck dumps t1's load and reports idle: now it is free for d1
    d1.report(truck, "crusher", "dumping", task_id="t1", loaded=True)
    assert d1.barrier(u).status == "accepted"
    d1.report(truck, "crusher", "idle")
    assigned = d1.rec.wait_status(u, "assigned")
    assert (assigned.truck_id, assigned.header.sender) == (truck, "d1")


def test_a_newcomer_does_not_book_a_truck_the_old_owner_keeps_busy(make_rig: MakeRig) -> None:
    d1 = make_rig(dispatcher_id="d1")
    truck = _truck_owned_by("d2")  # d1's while it is alone, d2's once d2 comes
    d1.alive(truck)
    d1.put_task("t1", truck_id=truck)
    d1.rec.wait_status("t1", "assigned")
    n = len(d1.rec.statuses("t1"))
    d2 = make_rig(dispatcher_id="d2", net=d1.bus)
    # d1 sees d2 come and re-publishes the status of the task it keeps the truck busy with
    again = d1.rec.wait_n_statuses("t1", n + 1)[n]
    assert (again.status, again.truck_id, again.header.sender) == ("assigned", truck, "d1")
    # (an in-memory put reaches every session at once: d2 has it queued now)
    u = _task_owned_by("d2")
    d2.put_task(u)
    assert d2.barrier(u).status == "accepted"  # truck is d2's, but busy with d1's t1
    # t1 ends (d1 still handles its own task): d2 may use the truck
    d1.trip(d1.rec.wait_route("t1.haul"))
    d1.report(truck, "crusher", "idle")
    d1.rec.wait_status("t1", "done")
    assigned = d2.rec.wait_status(u, "assigned")
    assert (assigned.truck_id, assigned.header.sender) == (truck, "d2")


# ===================================================================================== stop
def test_stop_answers_in_flight_requests_and_withdraws_the_token(make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool)
    pool = rig.held
    token = KEYS.alive_dispatcher("d1")
    rig.rec.wait_alive(token, True)
    answers = _run_concurrently(rig, _distinct_requests(3))
    pool.wait_held(3)
    stopped = threading.Event()

    def stop() -> None:
        rig.dispatcher.stop()
        stopped.set()

    stopper = threading.Thread(target=stop, daemon=True)
    stopper.start()
    rig.rec.wait_alive(token, False)  # the token goes first, while the plans are held
    assert not stopped.is_set()
    pool.release()
    got = [answers.get(timeout=TIMEOUT) for _ in range(3)]
    assert all(isinstance(a, Route) for _, a in got), got
    assert stopped.wait(TIMEOUT)
    stopper.join(TIMEOUT)
    assert rig.client.get(KEYS.plan(), raw(_GOOD), timeout_s=1.0) == []  # nobody serves now


# ================================================================ races forced with HeldPool
def test_a_leg_planned_on_a_terrain_replaced_meanwhile_is_replanned(make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool)
    pool = rig.held
    haul = oracle("crusher", "shovel-1")
    to_origin = oracle("park", "crusher", "empty")
    rect = block_across(haul.cells, avoid=(to_origin.cells,))
    update = block("slide", rect)
    new = edited(update)
    rig.put_task("t1", "crusher", "shovel-1", truck_id="truck-1")
    pool.wait_held(2)  # both legs accepted on the old terrain
    rig.update_terrain(update)
    rig.wait_terrain(new.version)
    pool.pass_through()
    rig.rec.wait_status("t1", "assigned")
    hauls = [r for r in rig.rec.routes() if r.route_id == "t1.haul"]
    assert [r.terrain_version for r in hauls] == [new.version]
    assert not set(route_cells(hauls[0])) & rect_cells(rect)
    assert_matches(hauls[0], oracle("crusher", "shovel-1", terrain=new))
    assert_matches(rig.rec.wait_route("t1.to_origin"),
                   oracle("park", "crusher", "empty", terrain=new))


def test_an_unnamed_task_refused_at_assignment_fails_instead_of_hanging(
        make_rig: MakeRig) -> None:
    rig = make_rig(queue_bound=3, pool=HeldPool)
    pool = rig.held
    rig.alive("truck-1")
    rig.put_task("t1")
    candidate = pool.wait_held(1)[0]  # truck-1's ETA to the origin
    answers = _run_concurrently(rig, _distinct_requests(2))
    pool.wait_held(3)  # the bound is full
    pool.release(lambda job: job.job_id == candidate.job_id)
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.OVERLOADED
    pool.release()
    for _ in range(2):
        assert isinstance(answers.get(timeout=TIMEOUT)[1], Route)


def test_a_request_racing_a_terrain_swap_is_retried_not_refused(make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool, site=OPEN)  # a swap race: the demo's corner is off-limits
    pool = rig.held
    pool.pass_through()
    gate = threading.Event()
    pool.set_terrain_gate = gate
    update = block("far", (0, 0, 2, 2))
    new = edited(update, OPEN.terrain)
    assert new.version != OPEN.terrain.version  # the corner was open: a swap happens
    rig.update_terrain(update)
    assert pool.set_terrain_entered.wait(TIMEOUT)  # the pool has switched, the service not yet
    answers = _run_concurrently(rig, [route_request("park", "crusher", "r1")])
    # the retry runs once the control thread has finished the swap, so let it finish
    gate.set()
    item = answers.get(timeout=TIMEOUT)
    assert not isinstance(item, Exception), item
    assert isinstance(item[1], Route), item[1]
    assert item[1].terrain_version == new.version


def test_two_dispatchers_do_not_give_one_truck_two_tasks(make_rig: MakeRig) -> None:
    rigs = [make_rig(dispatcher_id="d1", pool=HeldPool)]
    rigs.append(make_rig(dispatcher_id="d2", pool=HeldPool, net=rigs[0].bus))
    for r in rigs:
        r.held.pass_through()
    ids = [f"t{i}" for i in range(1, 40)]
    tasks = [next(t for t in ids if _owner(t) == r.dispatcher.dispatcher_id) for r in rigs]
    rigs[0].alive("truck-1")  # the only truck
    for r, t in zip(rigs, tasks, strict=True):
        r.put_task(t)
    for r, t in zip(rigs, tasks, strict=True):
        r.quiesce(t)
    # each owner's own recorder has seen its barrier, so every status before it
    truck_of = {t: r.rec.statuses(t)[-1].truck_id for r, t in zip(rigs, tasks, strict=True)}
    assert list(truck_of.values()).count("truck-1") == 1, truck_of


def test_a_truck_reporting_off_the_map_does_not_block_dispatch(rig: Rig) -> None:
    rig.alive("truck-1")
    rig.alive("truck-2")
    state = TruckState(header=rig.header("truck-2"), truck_id="truck-2", x=-1000.0, y=0.0)
    rig.client.put(KEYS.truck_state("truck-2"), encode(state))
    rig.put_task("t1")
    outcome = rig.rec.wait(lambda: [s for s in rig.rec.statuses("t1")
                                    if s.status in ("assigned", "failed")], "t1 decided")[0]
    rig.put_task("t2", "shovel-2", "dump-1", truck_id="truck-1")
    other = rig.rec.wait(lambda: [s for s in rig.rec.statuses("t2")
                                  if s.status in ("assigned", "failed")], "t2 decided")[0]
    assert (outcome.status, outcome.truck_id) == ("assigned", "truck-1"), outcome
    assert other.status == "failed"  # truck-1 is busy with t1


# -- a dispatcher that restarts on its store -------------------------------------------------
def status_get(rig: Rig, task_id: str) -> TaskStatus | Error:
    """``get .../tasks/{id}/status``: exactly one answer."""
    replies = rig.client.get(KEYS.task_status(task_id), b"", timeout_s=TIMEOUT)
    assert len(replies) == 1, replies
    (reply,) = replies
    return decode(TaskStatus, reply.payload) if reply.ok else decode(Error, reply.payload)


def test_a_restarted_dispatcher_takes_up_its_tasks_where_the_store_has_them(
        make_rig: MakeRig, tmp_path: Any) -> None:
    first_store = open_store(tmp_path)
    rig = make_rig(store=first_store)
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    rig.put_task("t2", "shovel-2", "dump-1", truck_id="truck-2")
    rig.rec.wait_status("t1", "assigned")
    rig.rec.wait_status("t2", "assigned")
    to_origin, haul = rig.rec.wait_route("t1.to_origin"), rig.rec.wait_route("t1.haul")
    rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin",
               revision=1)
    rig.rec.wait_status("t1", "in_progress")
    rig.trip(to_origin)
    rig.barrier("t1")  # the trip is handled (and stored)
    rig.close()  # the first dispatcher is gone; its store file stays
    first_store.close()

    store = open_store(tmp_path)
    again = make_rig(store=store)  # a new dispatcher, a new bus: it knows only the store
    assert status_get(again, "t1").status == "in_progress"  # type: ignore[union-attr]
    assert not again.rec.routes()  # nothing is sent before the trucks are seen
    again.alive("truck-1")
    again.alive("truck-2")
    resumed = again.rec.wait_status("t1", "in_progress")
    assert resumed.truck_id == "truck-1" and resumed.header.sender == "d1"
    assert again.rec.wait_status("t2", "assigned").truck_id == "truck-2"
    # the routes not yet driven again, the same ids and revisions (a truck that has them
    # ignores them); the first leg's trip was stored: it is not sent again
    sent_again = again.rec.wait_route("t1.haul")
    assert sent_again.model_dump(exclude={"header", "epoch"}) == \
        haul.model_dump(exclude={"header", "epoch"})
    assert (haul.epoch, sent_again.epoch, resumed.epoch) == (1, 2, 2)  # the restart's claim
    again.rec.wait_route("t2.to_origin")
    assert {r.route_id for r in again.rec.routes("truck-1")} == {"t1.haul"}
    got = status_get(again, "t1")
    assert isinstance(got, TaskStatus) and got.status == "in_progress"
    # a harmless repeat is not planned again; a changed one is refused, the original stands
    again.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    again.put_task("t1", "shovel-3", "crusher", truck_id="truck-1")
    refusal = again.rec.wait(lambda: again.rec.messages(KEYS.task_refused("t1"), TaskStatus),
                             "the refusal")[0]
    assert refusal.error is not None and refusal.error.code == ErrorCode.CONFLICT
    assert {s.status for s in again.rec.statuses("t1")} == {"in_progress"}
    assert all(r.revision == 1 for r in again.rec.routes())
    # the truck finishes: done, as if nothing had happened (the first leg's trip was stored)
    again.trip(haul)
    again.report("truck-1", "crusher", "idle")
    assert again.rec.wait_status("t1", "done").truck_id == "truck-1"
    assert [s.status for s in store.history("t1")][-1] == "done"
    # and truck-1 is free for new work on the new dispatcher
    again.put_task("t3", "shovel-2", "crusher", truck_id="truck-1")
    assert again.rec.wait_status("t3", "assigned").truck_id == "truck-1"
    again.close()
    store.close()


def test_a_task_accepted_but_not_planned_is_planned_when_its_truck_reports(
        make_rig: MakeRig, tmp_path: Any) -> None:
    first_store = open_store(tmp_path)
    rig = make_rig(store=first_store, pool=HeldPool)  # its plans never come
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-4")
    rig.held.wait_held(2)
    rig.close()
    first_store.close()

    with open_store(tmp_path) as store:
        again = make_rig(store=store)
        assert status_get(again, "t1").status == "accepted"  # type: ignore[union-attr]
        again.put_task("t2", "shovel-2", "crusher", truck_id="truck-4")  # reserved for t1
        assert again.rec.wait_status("t2", "failed").error.code == ErrorCode.CONFLICT  # type: ignore[union-attr]
        again.report("truck-4", "shovel-3", "idle")
        again.rec.wait_status("t1", "assigned")
        assert_matches(again.rec.wait_route("t1.to_origin"), oracle("shovel-3", "shovel-1",
                                                                    "empty"))
        again.close()


def test_status_get_answers_the_latest_status_or_unknown_task(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    got = status_get(rig, "t1")
    assert isinstance(got, TaskStatus) and got == rig.rec.statuses("t1")[-1]
    err = status_get(rig, "nope")
    assert isinstance(err, Error) and err.code == ErrorCode.UNKNOWN_TASK


def test_stored_terrain_edits_are_replayed_before_anything_is_answered(
        make_rig: MakeRig, tmp_path: Any) -> None:
    c, r = LOC["shovel-3"]
    ring = [(c - 4, r - 4, c + 4, r - 3), (c - 4, r + 3, c + 4, r + 4),
            (c - 4, r - 4, c - 3, r + 4), (c + 3, r - 4, c + 4, r + 4)]
    update = block("wall", *ring)
    walled = edited(update)
    with open_store(tmp_path) as store:
        rig = make_rig(store=store)
        rig.update_terrain(update)
        rig.wait_terrain(walled.version)
        rig.close()
    with open_store(tmp_path) as store:
        again = make_rig(store=store)
        # the very first request is answered on the edited terrain
        assert again.error(route_request("park", "shovel-3", "first")).code == \
            ErrorCode.UNREACHABLE
        assert again.rec.wait_metrics(lambda m: True, "metrics").terrain_version == \
            walled.version
        again.close()


def test_a_truck_that_reappears_gets_its_status_and_routes_again(rig: Rig) -> None:
    token = rig.alive("truck-1")
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    first = [rig.rec.wait_route("t1.to_origin"), rig.rec.wait_route("t1.haul")]
    rig.trip(first[0])
    token.close()  # its link is cut: the token goes
    rig.rec.wait_alive(KEYS.alive_truck("truck-1"), False)
    rig.alive("truck-1")  # and comes back
    rig.rec.wait_status("t1", "assigned", count=2)
    routes = rig.rec.wait(lambda: (r := rig.rec.routes("truck-1"))[2:] and r, "the haul again")
    assert [r.route_id for r in routes] == ["t1.to_origin", "t1.haul", "t1.haul"]
    assert routes[2].model_dump(exclude={"header"}) == first[1].model_dump(exclude={"header"})


def run_to_done(rig: Rig, task_id: str, truck: str, origin: str, destination: str) -> None:
    """Put a named task and drive it as a truck would, until it is done."""
    rig.put_task(task_id, origin, destination, truck_id=truck)
    rig.rec.wait_status(task_id, "assigned")
    legs = [rig.rec.wait_route(f"{task_id}.to_origin"), rig.rec.wait_route(f"{task_id}.haul")]
    rig.report(truck, origin, "to_origin", task_id=task_id, route_id=legs[0].route_id,
               revision=1)
    for leg in legs:
        rig.trip(leg)
    rig.report(truck, destination, "idle")
    rig.rec.wait_status(task_id, "done")


def test_finished_tasks_leave_memory_past_the_retention_and_the_store_still_answers(
        make_rig: MakeRig, tmp_path: Any) -> None:
    with open_store(tmp_path) as store:
        rig = make_rig(store=store, finished_tasks_kept=1, pool=HeldPool)
        rig.held.pass_through()
        run_to_done(rig, "t1", "truck-1", "shovel-1", "crusher")
        run_to_done(rig, "t2", "truck-1", "shovel-2", "crusher")  # t1 leaves memory
        assert "t1" not in rig.dispatcher.book._tasks and "t2" in rig.dispatcher.book._tasks
        jobs = len(rig.held.submitted)
        got = status_get(rig, "t1")  # read from the store
        assert isinstance(got, TaskStatus) and got.status == "done"
        rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")  # a repeat: not new
        rig.rec.wait_status("t1", "done", count=2)
        rig.barrier("t2")
        assert len(rig.held.submitted) == jobs and "t1" not in rig.dispatcher.book._tasks


def test_a_queued_request_is_answered_timeout_at_its_deadline_and_only_once(
        make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool)
    payload = {**route_request("park", "crusher", "late"), "timeout_s": 0.5}
    sent = time.monotonic()
    got = rig.error(payload)  # answered while its job is still held in the queue
    assert got.code == ErrorCode.TIMEOUT and "not planned" in got.message
    assert time.monotonic() - sent < TIMEOUT
    (job,) = rig.held.wait_held(1)
    assert job.deadline is not None and time.monotonic() >= job.deadline
    rig.held.pass_through()  # the pool drops it unplanned; no second answer goes out
    m = rig.rec.wait_metrics(lambda m: m.queue_depth == 0, "the queue empty")
    assert m.requests.get("route:timeout") == 1 and m.nodes_expanded == 0


def test_a_route_request_carries_its_deadline_the_clients_capped_by_the_servers(
        make_rig: MakeRig) -> None:
    rig = make_rig(pool=HeldPool, request_timeout_s=30.0)
    answers: queue.Queue[Any] = queue.Queue()
    before = time.monotonic()
    for rid, timeout in (("short", 5.0), ("long", 500.0), ("none", None)):
        payload = route_request("park", "crusher", rid)
        if timeout is not None:
            payload["timeout_s"] = timeout
        threading.Thread(target=lambda p=payload: answers.put(rig.request(p)),
                         daemon=True).start()
    jobs = rig.held.wait_held(3)
    after = time.monotonic()
    waits = sorted(j.deadline - before for j in jobs if j.deadline is not None)
    assert len(waits) == 3
    assert 5.0 <= waits[0] <= 5.0 + (after - before)  # the client's
    for w in waits[1:]:  # capped at the server's 30 s
        assert 30.0 <= w <= 30.0 + (after - before)
    rig.held.pass_through()
    for _ in range(3):
        assert isinstance(answers.get(timeout=TIMEOUT), Route)
    for bad in (0, -1, float("inf"), 7200):
        payload = route_request("park", "crusher", "bad")
        payload["timeout_s"] = bad
        assert rig.error(raw(json.dumps(payload, allow_nan=True).encode())).field == "timeout_s"


def test_dispatchers_on_one_store_apply_terrain_updates_in_the_logs_order(
        make_rig: MakeRig, tmp_path: Any) -> None:
    """Two updates reach two dispatchers in opposite orders: both end on one version,
    the log's, and each update is applied once."""
    u1, u2 = block("u1", (30, 30, 32, 32)), block("u2", (40, 10, 41, 12))
    base = OPEN.terrain  # update plumbing: on the demo's roads these cells are off-limits
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, site=OPEN)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, site=OPEN)
        key = KEYS.terrain_updates()
        a.dispatcher.terrain_worker.submit(key, raw(u1))  # as if the bus had reordered them
        b.dispatcher.terrain_worker.submit(key, raw(u2))
        a.dispatcher.terrain_worker.submit(key, raw(u2))
        b.dispatcher.terrain_worker.submit(key, raw(u1))
        both = edited(u2, edited(u1, base)).version
        assert both == edited(u1, edited(u2, base)).version  # blocks commute: one version
        assert len({base.version, edited(u1, base).version, edited(u2, base).version,
                    both}) == 4  # each update changes the terrain
        a.wait_terrain(both)
        b.wait_terrain(both)
        log_ = one.terrain_updates()
        assert [e.update.update_id for e in log_] in (["u1", "u2"], ["u2", "u1"])
        assert log_[0].version_before == base.version
        assert log_[1].version_before == log_[0].version_after
        assert log_[1].version_after == both


def test_a_dispatcher_that_missed_an_update_catches_up_from_the_log(
        make_rig: MakeRig, tmp_path: Any) -> None:
    update = block("closure", (30, 30, 34, 34))
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, lease_ttl_s=2.0)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, lease_ttl_s=2.0)
        a.dispatcher.terrain_worker.submit(KEYS.terrain_updates(), raw(update))  # b never gets it
        a.wait_terrain(edited(update).version)
        b.wait_terrain(edited(update).version)  # from the log, at its next look


def test_a_late_joiner_answers_on_the_newest_logged_terrain(
        make_rig: MakeRig, tmp_path: Any) -> None:
    first = oracle("park", "shovel-1")
    update = block("closure", block_across(first.cells))
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one)
        a.update_terrain(update)
        a.wait_terrain(edited(update).version)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus)  # joins after the closure
        for rid in (f"late-{i}" for i in range(6)):  # answered by either: both are current
            got = b.route(route_request("park", "shovel-1", rid))
            assert got.terrain_version == edited(update).version
            assert not set(route_cells(got)) & rect_cells(update["ops"][0]["region"]["rect"])


def test_a_repeated_terrain_message_is_applied_once(rig: Rig) -> None:
    raise_ = {"update_id": "raise", "ops": [{"op": "add_z", "region": {"rect": [5, 5, 6, 6]},
                                            "z_m": 1.0}]}
    rig.update_terrain(raise_)
    rig.wait_terrain(edited(raise_).version)
    rig.update_terrain(raise_)  # the same message again (a resend): not raised twice
    m = rig.rec.wait_metrics(lambda m: m.requests.get("terrain:repeat", 0) == 1, "a repeat")
    assert m.terrain_version == edited(raise_).version


def test_a_slow_terrain_update_does_not_hold_the_control_thread(
        make_rig: MakeRig, monkeypatch: pytest.MonkeyPatch) -> None:
    import dispatcher.service.terrain as service_terrain

    gate, entered = threading.Event(), threading.Event()
    real = service_terrain.apply_update

    def slow(terrain: Terrain, update: TerrainUpdate) -> Any:
        entered.set()
        assert gate.wait(TIMEOUT), "the test never opened the gate"
        return real(terrain, update)

    monkeypatch.setattr(service_terrain, "apply_update", slow)
    rig = make_rig()
    update = block("slow", (30, 30, 31, 31))
    rig.update_terrain(update)
    assert entered.wait(TIMEOUT)
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")  # handled meanwhile
    assert rig.rec.wait_status("t1", "assigned").truck_id == "truck-1"
    assert rig.route(route_request("park", "shovel-1")).terrain_version == SITE.terrain.version
    gate.set()
    rig.wait_terrain(edited(update).version)


def test_two_dispatchers_on_one_store_log_a_terrain_update_once(
        make_rig: MakeRig, tmp_path: Any) -> None:
    update = block("closure", (30, 30, 34, 34))
    # update plumbing: on the demo's roads these cells are off-limits, the edit a no-op
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, site=OPEN)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, site=OPEN)
        a.update_terrain(update)  # both receive it and both apply it
        version = edited(update, OPEN.terrain).version
        assert version != OPEN.terrain.version
        a.wait_terrain(version)
        b.wait_terrain(version)
        assert [(e.version_before, e.version_after) for e in one.terrain_updates()] == \
            [(OPEN.terrain.version, version)]
        a.close()
        b.close()
    with open_store(tmp_path) as store:  # and a restart replays that one edit
        again = make_rig(store=store, site=OPEN)
        assert again.rec.wait_metrics(lambda m: True, "metrics").terrain_version == version
        again.close()


# -- several dispatchers on one store: leases -------------------------------------------------
LEASE_TTL_S = 2.0  # short, so a takeover takes seconds; renewals every 0.5 s


def truck_holders(store: TaskStore) -> dict[str, str]:
    return {x.name.removeprefix("truck:"): x.holder for x in store.leases()
            if x.name.startswith("truck:") and x.live}


def preferred(truck_id: str, dispatchers: tuple[str, ...] = ("d1", "d2")) -> str:
    return sorted(dispatchers)[zlib.crc32(truck_id.encode()) % len(dispatchers)]


def test_two_dispatchers_on_one_store_share_the_trucks_through_leases(
        make_rig: MakeRig, tmp_path: Any) -> None:
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, lease_ttl_s=LEASE_TTL_S)
        fleet = [t.truck_id for t in SITE.fleet]
        assert truck_holders(one) == dict.fromkeys(fleet, "d1")  # alone: every truck
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, lease_ttl_s=LEASE_TTL_S)
        split = {t: preferred(t) for t in fleet}
        poll(lambda: truck_holders(one) == split,
             lambda: f"the trucks split by preference {split}, have {truck_holders(one)}")
        for truck in fleet:  # a named task goes to its truck's holder, and only to it
            a.put_task(f"task-{truck}", truck_id=truck)
        for truck in fleet:
            got = a.rec.wait_status(f"task-{truck}", "assigned")
            assert (got.header.sender, got.epoch) == (split[truck], 1)
            assert [s.header.sender for s in a.rec.statuses(f"task-{truck}")] == \
                [split[truck]] * 3  # accepted, planned, assigned: from one dispatcher
        for truck in fleet:
            route = a.rec.wait_route(f"task-{truck}.to_origin", truck_id=truck)
            assert (route.header.sender, route.epoch) == (split[truck], 1)
        b.close()


def test_a_busy_truck_changes_hands_only_once_its_task_is_done(
        make_rig: MakeRig, tmp_path: Any) -> None:
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, lease_ttl_s=LEASE_TTL_S)
        moving = next(t.truck_id for t in SITE.fleet if preferred(t.truck_id) == "d2")
        a.alive(moving)
        a.put_task("t1", "shovel-1", "crusher", truck_id=moving)
        a.rec.wait_status("t1", "assigned")
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, lease_ttl_s=LEASE_TTL_S)
        others = {t.truck_id for t in SITE.fleet} - {moving}
        poll(lambda: all(truck_holders(one).get(t) == preferred(t) for t in others),
             "the free trucks split by preference")
        assert truck_holders(one)[moving] == "d1"  # busy: kept
        a.report(moving, "park", "to_origin", task_id="t1", route_id="t1.to_origin",
                 revision=1)
        a.trip(a.rec.wait_route("t1.to_origin"))
        a.report(moving, "shovel-1", "hauling", task_id="t1", route_id="t1.haul", revision=1,
                 loaded=True)
        a.trip(a.rec.wait_route("t1.haul"))
        a.report(moving, "crusher", "idle")
        assert a.rec.wait_status("t1", "done").header.sender == "d1"
        poll(lambda: truck_holders(one).get(moving) == "d2", f"{moving} handed to d2")
        a.put_task("t2", "shovel-2", "crusher", truck_id=moving)
        assert a.rec.wait_status("t2", "assigned").header.sender == "d2"
        b.close()


def test_a_dead_dispatchers_trucks_and_open_tasks_go_to_a_survivor(
        make_rig: MakeRig, tmp_path: Any) -> None:
    """d1 dies (its store shut first, so it gives nothing up: its leases must expire);
    d2 takes its trucks, claims its open task at epoch 2, sends the truck its routes
    again, and finishes the task on the truck's reports."""
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, lease_ttl_s=LEASE_TTL_S)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, lease_ttl_s=LEASE_TTL_S)
        truck = next(t.truck_id for t in SITE.fleet if preferred(t.truck_id) == "d1")
        poll(lambda: truck_holders(two).get(truck) == "d1", f"{truck} held by d1")
        b.alive(truck)
        b.put_task("t1", "shovel-1", "crusher", truck_id=truck)
        b.rec.wait_status("t1", "assigned")
        first = b.rec.wait_route("t1.to_origin")
        b.report(truck, "park", "to_origin", task_id="t1", route_id="t1.to_origin",
                 revision=1)
        assert b.rec.wait_status("t1", "in_progress").header.sender == "d1"
        one.close()  # d1 cannot give its leases up: they expire
        a.close()
        taken = b.rec.wait(lambda: [s for s in b.rec.statuses("t1")
                                    if s.header.sender == "d2"], "d2's status of t1")[0]
        assert (taken.status, taken.truck_id, taken.epoch) == ("in_progress", truck, 2)
        again = b.rec.wait(lambda: [r for r in b.rec.routes(truck) if r.route_id ==
                                    "t1.to_origin" and r.header.sender == "d2"], "route again")
        assert (again[0].revision, again[0].waypoints) == (1, first.waypoints)
        b.trip(first)
        b.report(truck, "shovel-1", "hauling", task_id="t1", route_id="t1.haul", revision=1,
                 loaded=True)
        b.report(truck, "crusher", "idle")
        done = b.rec.wait_status("t1", "done")
        assert (done.header.sender, done.epoch) == ("d2", 2)
        stored = two.task("t1")
        assert stored is not None and (stored.owner, stored.epoch) == ("d2", 2)
        assert truck_holders(two) == dict.fromkeys((t.truck_id for t in SITE.fleet), "d2")
        b.close()


def test_a_dispatcher_whose_task_was_claimed_is_fenced_and_publishes_nothing_for_it(
        make_rig: MakeRig, tmp_path: Any) -> None:
    """d1 stops renewing (a pause) but lives on; once d2 has claimed its task, d1's next
    write for it is refused by the store, so d1 lets the task go without a word."""
    with open_store(tmp_path) as one, open_store(tmp_path) as two:
        a = make_rig(dispatcher_id="d1", store=one, lease_ttl_s=LEASE_TTL_S)
        b = make_rig(dispatcher_id="d2", store=two, net=a.bus, lease_ttl_s=LEASE_TTL_S)
        truck = next(t.truck_id for t in SITE.fleet if preferred(t.truck_id) == "d1")
        poll(lambda: truck_holders(two).get(truck) == "d1", f"{truck} held by d1")
        b.alive(truck)
        b.put_task("t1", "shovel-1", "crusher", truck_id=truck)
        b.rec.wait_status("t1", "assigned")
        keeper = a.dispatcher.leases
        assert keeper is not None
        keeper._stopping.set()  # its lease thread ends; nothing is given up
        keeper.wake()
        poll(lambda: getattr(two.task("t1"), "owner", None) == "d2", "d2 to claim t1")
        b.rec.wait(lambda: [s for s in b.rec.statuses("t1") if s.header.sender == "d2"],
                   "d2's status of t1")
        b.report(truck, "park", "to_origin", task_id="t1", route_id="t1.to_origin",
                 revision=1)  # both dispatchers hear it; only d2 may act on it
        b.rec.wait(lambda: [s for s in b.rec.statuses("t1")
                            if s.header.sender == "d2" and s.status == "in_progress"],
                   "d2's in_progress")
        poll(lambda: "t1" not in a.dispatcher.book._tasks, "d1 to let t1 go")
        assert {s.header.sender for s in b.rec.statuses("t1") if s.epoch == 2} == {"d2"}
        assert all(s.header.sender == "d2" for s in b.rec.statuses("t1")[3:])
        b.close()


def test_a_lost_haul_trip_report_does_not_park_the_truck(rig: Rig) -> None:
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    to_origin = rig.rec.wait_route("t1.to_origin")
    rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin",
               revision=1)
    rig.trip(to_origin)
    rig.report("truck-1", "shovel-1", "hauling", task_id="t1", route_id="t1.haul", revision=1,
               loaded=True)
    # the haul's TripReport is lost (a cut); the truck dumps and says it is idle and empty
    rig.report("truck-1", "crusher", "idle")
    assert rig.rec.wait_status("t1", "done").truck_id == "truck-1"
    rig.put_task("t2", "shovel-2", "crusher", truck_id="truck-1")  # and it works again
    rig.rec.wait_status("t2", "assigned")


def test_a_truck_whose_whole_cycle_was_lost_is_done_on_its_last_task(rig: Rig) -> None:
    """A cut of the link while the truck drove, loaded, hauled and dumped: every trip report
    and state of it lost; its next state names the task it last dumped."""
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin",
               revision=1)
    rig.rec.wait_status("t1", "in_progress")
    rig.report("truck-1", "crusher", "idle", last_task="t0")  # another task's: not proof
    assert rig.barrier("t1").status == "in_progress"
    rig.report("truck-1", "crusher", "idle", last_task="t1")
    assert rig.rec.wait_status("t1", "done").truck_id == "truck-1"


class FlakyStore(SqliteStore):
    """A real SQLite store whose next ``fail`` writes raise StoreError (the database gone)."""

    fail = 0

    def _flake(self) -> None:
        if self.fail > 0:
            self.fail -= 1
            raise StoreError(f"{self.path}: terminating connection (a test's outage)")

    def record_status(self, status: TaskStatus, **kw: Any) -> None:
        self._flake()
        super().record_status(status, **kw)

    def put_leg(self, task_id: str, leg: Any, **kw: Any) -> None:
        self._flake()
        super().put_leg(task_id, leg, **kw)


@pytest.mark.parametrize("failures", [1, 2, 3])
def test_a_store_outage_while_a_task_is_taken_neither_fails_nor_strands_it(
        make_rig: MakeRig, tmp_path: Any, failures: int) -> None:
    store = FlakyStore(tmp_path / "flaky.sqlite3")
    try:
        rig = make_rig(store=store)
        rig.alive("truck-1")
        rig.report("truck-1", "park", "idle")
        store.fail = failures  # the accepted status, then the legs or the planned status
        rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
        assigned = rig.rec.wait_status("t1", "assigned")  # taken up again, on a tick
        assert assigned.truck_id == "truck-1"
        assert "failed" not in rig.rec.states("t1")
        m = rig.rec.wait_metrics(lambda m: m.requests.get("task:unavailable", 0) >= 1,
                                 "the outage counted")
        assert m.errors.get("internal", 0) == 0
        rig.close()
    finally:
        store.close()


def test_an_idle_report_before_the_load_does_not_end_the_task(rig: Rig) -> None:
    rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin",
               revision=1)
    rig.rec.wait_status("t1", "in_progress")
    rig.report("truck-1", "park", "idle")  # never loaded: not done
    assert rig.barrier("t1").status == "in_progress"


def test_a_silent_trucks_unnamed_task_goes_to_another_truck(make_rig: MakeRig) -> None:
    rig = make_rig(truck_silence_s=0.5)
    token = rig.alive("truck-1")
    rig.put_task("t1", "shovel-1", "crusher")  # unnamed: truck-1 is the only one alive
    assert rig.rec.wait_status("t1", "assigned").truck_id == "truck-1"
    rig.alive("truck-2")
    token.close()  # truck-1 goes silent
    again = rig.rec.wait_status("t1", "assigned", count=2)
    assert again.truck_id == "truck-2"
    states = [(s.status, s.truck_id) for s in rig.rec.statuses("t1")]
    assert ("accepted", None) in states[states.index(("assigned", "truck-1")):]
    moved = rig.rec.wait_route("t1.haul", truck_id="truck-2")
    assert_matches(moved, oracle("shovel-1", "crusher", "loaded"))


def test_a_silent_trucks_named_task_fails_unavailable(make_rig: MakeRig) -> None:
    rig = make_rig(truck_silence_s=0.5)
    token = rig.alive("truck-3")
    rig.put_task("t1", truck_id="truck-3")
    rig.rec.wait_status("t1", "assigned")
    token.close()
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.UNAVAILABLE
    assert "truck-3" in failed.error.message and failed.error.field == "truck_id"


def test_a_truck_that_gets_nowhere_has_its_leg_sent_again_then_loses_its_task(
        make_rig: MakeRig) -> None:
    rig = make_rig(progress_deadline_s=0.5)
    rig.alive("truck-3")
    rig.put_task("t1", truck_id="truck-3")
    rig.rec.wait_status("t1", "assigned")
    stuck = {"task_id": "t1", "route_id": "t1.to_origin", "revision": 1}
    rig.report("truck-3", "park", "to_origin", **stuck)  # online, "driving", never moving
    again = rig.rec.wait_route("t1.to_origin", revision=2)  # planned again from the truck
    assert route_cells(again)[0] == LOC["park"]
    rig.report("truck-3", "park", "to_origin", **stuck)
    failed = rig.rec.wait_status("t1", "failed")
    assert failed.error is not None and failed.error.code == ErrorCode.TIMEOUT
    assert "truck-3" in failed.error.message and failed.error.field == "truck_id"


def test_a_stuck_trucks_unnamed_task_goes_to_another_truck(make_rig: MakeRig) -> None:
    rig = make_rig(progress_deadline_s=0.5)
    rig.alive("truck-1")
    rig.put_task("t1", "shovel-1", "crusher")  # unnamed: truck-1 is the only one alive
    assert rig.rec.wait_status("t1", "assigned").truck_id == "truck-1"
    rig.report("truck-1", "park", "idle")  # it never sets off
    rig.rec.wait_route("t1.to_origin", revision=2)
    rig.alive("truck-2")
    rig.report("truck-2", "park", "idle")
    assert rig.rec.wait_status("t1", "assigned", count=2).truck_id == "truck-2"
    rig.put_task("t2", "shovel-2", "crusher")  # truck-1 is free but stuck: t2 waits
    assert rig.barrier("t2").status == "accepted"
    rig.report("truck-1", "shovel-3", "idle")  # it moved: work for it again
    assert rig.rec.wait_status("t2", "assigned").truck_id == "truck-1"


def test_a_long_wait_at_the_shovel_is_not_a_stuck_truck(make_rig: MakeRig) -> None:
    rig = make_rig(progress_deadline_s=0.3)
    rig.alive("truck-3")
    rig.put_task("t1", truck_id="truck-3")
    rig.rec.wait_status("t1", "assigned")
    rig.report("truck-3", "shovel-1", "queued", task_id="t1")
    rig.rec.wait_status("t1", "in_progress")
    rig.rec.wait_metrics(lambda m: m.header.stamp > rig.rec.statuses("t1")[-1].header.stamp
                         + timedelta(seconds=1.5), "1.5 s later (5 deadlines)", "d1")
    assert rig.barrier("t1").status == "in_progress"
    assert {r.revision for r in rig.rec.routes("truck-3")} == {1}  # never planned again


def test_a_restart_that_missed_the_haul_trip_ends_the_task_on_the_trucks_idle_report(
        make_rig: MakeRig, tmp_path: Any) -> None:
    with open_store(tmp_path) as store:
        rig = make_rig(store=store)
        rig.alive("truck-1")
        rig.put_task("t1", "shovel-1", "crusher", truck_id="truck-1")
        rig.rec.wait_status("t1", "assigned")
        to_origin = rig.rec.wait_route("t1.to_origin")
        rig.report("truck-1", "park", "to_origin", task_id="t1", route_id="t1.to_origin",
                   revision=1)
        rig.trip(to_origin)
        rig.barrier("t1")
        rig.close()  # killed while the truck hauls; its haul TripReport goes nowhere
    with open_store(tmp_path) as store:
        again = make_rig(store=store)
        again.alive("truck-1")
        again.rec.wait_route("t1.haul")  # sent again: the truck has it, and ignores it
        again.report("truck-1", "crusher", "idle")  # dumped: idle, empty, free
        assert again.rec.wait_status("t1", "done").truck_id == "truck-1"
        again.close()


# =========================================================================== operator console
def ask(rig: Rig, key: str, payload: dict[str, Any] | bytes = b"") -> list[Any]:
    """A get whose every reply is decoded: an Error for an error reply, else the JSON."""
    replies = rig.client.get(key, raw(payload), timeout_s=TIMEOUT)
    assert replies and replies[-1].payload != b"Timeout", replies
    return [json.loads(r.payload) if r.ok else decode(Error, r.payload) for r in replies]


def cancel(rig: Rig, task_id: str, reason: str | None = None) -> TaskStatus | Error:
    body: dict[str, Any] = {"task_id": task_id} | ({"reason": reason} if reason else {})
    (got,) = ask(rig, KEYS.task_cancel(task_id), body)
    return got if isinstance(got, Error) else TaskStatus.model_validate(got)


def test_cancelling_a_task_under_way_stops_its_truck_and_frees_it(rig: Rig) -> None:
    rig.alive("truck-1")
    rig.report("truck-1", "park", "idle")
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    rig.rec.wait_route("t1.to_origin")
    to_origin = route_cells(rig.rec.wait_route("t1.to_origin"))
    at = to_origin[len(to_origin) // 2]
    rig.report("truck-1", at, "to_origin", task_id="t1", route_id="t1.to_origin", revision=1)
    rig.rec.wait_status("t1", "in_progress")
    got = cancel(rig, "t1", "shovel-1 broke down")
    assert isinstance(got, TaskStatus) and got.status == "failed" and got.error is not None
    assert got.error.code == ErrorCode.CANCELLED and "shovel-1 broke down" in got.error.message
    assert rig.rec.wait_status("t1", "failed") == got  # published as answered
    stop = rig.rec.wait_route("t1.to_origin", revision=2, truck_id="truck-1")
    assert stop.cancelled is True and stop.eta_s == 0.0 and stop.task_id == "t1"
    assert route_cells(stop) == [at]  # where the truck last said it was
    assert not [r for r in rig.rec.routes() if r.route_id == "t1.haul" and r.revision > 1]
    # the truck is free at once: a new task for it is planned from where it stopped
    rig.put_task("t2", "shovel-2", "dump-1", truck_id="truck-1")
    assert rig.rec.wait_status("t2", "assigned").truck_id == "truck-1"
    assert route_cells(rig.rec.wait_route("t2.to_origin"))[0] == at
    # a finished task stands as it ended; an unknown one is unknown; a key that differs refused
    again = cancel(rig, "t1")
    assert isinstance(again, Error) and again.code == ErrorCode.CONFLICT
    assert isinstance(cancel(rig, "nope"), Error)
    assert cancel(rig, "nope").code == ErrorCode.UNKNOWN_TASK  # type: ignore[union-attr]
    (odd,) = ask(rig, KEYS.task_cancel("t2"), {"task_id": "t1"})
    assert isinstance(odd, Error) and odd.code == ErrorCode.BAD_REQUEST
    (bad,) = ask(rig, KEYS.task_cancel("t2"), b"{not json")
    assert isinstance(bad, Error) and bad.code == ErrorCode.BAD_REQUEST
    assert rig.rec.states("t2")[-1] == "assigned"  # neither touched t2
    m = rig.rec.wait_metrics(lambda m: m.requests.get("cancel:cancelled") == 1, "a cancel")
    assert m.requests.get("cancel:conflict") == 1


def test_cancelling_a_queued_task_takes_it_out_of_the_queue(rig: Rig) -> None:
    rig.put_task("t1")  # unnamed, and no truck has reported: it waits for one
    rig.rec.wait_status("t1", "accepted")
    got = cancel(rig, "t1")
    assert isinstance(got, TaskStatus) and got.error is not None
    assert (got.status, got.error.code, got.truck_id) == ("failed", ErrorCode.CANCELLED, None)
    rig.put_task("t2", truck_id="truck-2")  # a barrier task: the truck reports after it
    rig.rec.wait_status("t2", "assigned")
    rig.alive("truck-3")
    rig.report("truck-3", "park", "idle")  # a free truck comes: t1 is not given to it
    rig.put_task("t3", truck_id="truck-3")
    assert rig.rec.wait_status("t3", "assigned").truck_id == "truck-3"
    assert rig.rec.states("t1") == ["accepted", "failed"]
    assert not [r for r in rig.rec.routes() if r.task_id == "t1"]


def test_the_task_list_is_newest_first_filtered_and_bounded(rig: Rig) -> None:
    rig.put_task("t1", truck_id="truck-1")
    rig.put_task("t2", truck_id="truck-2")
    rig.put_task("t3", truck_id="truck-99")  # unknown truck: failed
    rig.rec.wait_status("t2", "assigned")
    rig.rec.wait_status("t1", "assigned")
    rig.rec.wait_status("t3", "failed")
    (everything,) = ask(rig, KEYS.tasks_query())
    assert everything["dispatcher_id"] == "d1" and not everything["truncated"]
    assert [t["task_id"] for t in everything["tasks"]] == ["t3", "t2", "t1"]
    assert [t["status"] for t in everything["tasks"]] == ["failed", "assigned", "assigned"]
    assert everything["tasks"][1] == json.loads(encode(rig.rec.statuses("t2")[-1]))
    (live,) = ask(rig, KEYS.tasks_query(), {"status": ["assigned"], "limit": 1})
    assert [t["task_id"] for t in live["tasks"]] == ["t2"] and live["truncated"]
    (bad,) = ask(rig, KEYS.tasks_query(), {"status": ["lost"]})
    assert isinstance(bad, Error) and bad.code == ErrorCode.BAD_REQUEST


def test_the_truck_list_shows_each_trucks_report_task_and_time_left(rig: Rig) -> None:
    rig.alive("truck-1")
    rig.report("truck-1", "park", "idle")
    rig.put_task("t1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    legs = [rig.rec.wait_route("t1.to_origin"), rig.rec.wait_route("t1.haul")]
    at = route_cells(legs[0])[3]
    rig.report("truck-1", at, "to_origin", task_id="t1", route_id="t1.to_origin", revision=1,
               progress=0.25)
    rig.rec.wait_status("t1", "in_progress")
    (reply,) = ask(rig, KEYS.trucks_query())
    trucks = {t["truck_id"]: t for t in reply["trucks"]}
    assert sorted(trucks) == sorted(t.truck_id for t in SITE.fleet)
    one = trucks["truck-1"]
    x, y, z = SITE.terrain.world(*at)
    assert (one["alive"], one["status"], one["task_id"], one["task_status"]) == (
        True, "to_origin", "t1", "in_progress")
    assert (one["x"], one["y"], one["z"]) == pytest.approx((x, y, z))
    assert one["eta_s"] == pytest.approx(0.75 * legs[0].eta_s + legs[1].eta_s)
    other = trucks["truck-2"]
    assert (other["alive"], other.get("status"), other.get("task_id"), other.get("eta_s")) == (
        False, None, None, None)


def test_each_terrain_update_says_what_it_made_and_the_history_lists_them(
        make_rig: MakeRig) -> None:
    rig = make_rig(site=OPEN)  # update outcomes: the demo's (2, 2) corner is off-limits
    applied_key = KEYS.terrain_applied("d1")

    def applied(update_id: str) -> list[dict[str, Any]]:
        return [json.loads(p) for k, p in rig.rec.puts
                if k == applied_key and json.loads(p)["update_id"] == update_id]

    rig.put_task("t1", "crusher", "shovel-1", truck_id="truck-1")
    rig.rec.wait_status("t1", "assigned")
    haul = route_cells(rig.rec.wait_route("t1.haul"))
    slide = block("slide", block_across(haul, site=OPEN))
    rig.update_terrain(slide)
    (told,) = rig.rec.wait(lambda: applied("slide"), "the slide's outcome")
    after = edited(slide, OPEN.terrain)
    assert told["outcome"] == "applied" and told["rerouted"] == ["truck-1"]
    assert (told["version_before"], told["version_after"]) == (OPEN.terrain.version,
                                                               after.version)
    assert told["changed_cells"] == 9
    far = block("far", (2, 2, 3, 3))
    rig.update_terrain(far)
    (told_far,) = rig.rec.wait(lambda: applied("far"), "the far block's outcome")
    assert told_far["outcome"] == "applied" and told_far.get("rerouted", []) == []
    rig.update_terrain(far)  # the same message again
    rig.update_terrain(block("again", (2, 2, 3, 3)))  # another id, but changes nothing
    off = block("off", (OPEN.terrain.cols + 1, 0, OPEN.terrain.cols + 5, 3))  # wholly off
    rig.update_terrain(off)
    outcomes = rig.rec.wait(lambda: (len(applied("far")) == 2 and applied("again")
                                     and applied("off")) and
                            (applied("far")[1], applied("again")[0], applied("off")[0]),
                            "the outcomes of a repeat, a no-op and a bad update")
    assert [o["outcome"] for o in outcomes] == ["repeat", "unchanged", "failed"]
    assert outcomes[2]["error"]["code"] == "out_of_bounds"
    assert outcomes[0]["version_after"] == edited(far, after).version
    (history,) = ask(rig, KEYS.terrain_history())
    assert history["base_version"] == OPEN.terrain.version
    assert history["current_version"] == edited(far, after).version
    assert [(e["seq"], e["update"]["update_id"], e["version_before"]) for e in
            history["entries"]] == [(1, "slide", OPEN.terrain.version), (2, "far", after.version)]
    assert history["entries"][0]["update"] == TerrainUpdate.model_validate(slide).model_dump(
        mode="json", exclude_none=True)
