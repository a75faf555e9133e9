"""The discrete-event model: trucks, shovels, dumps and mine control on one simpy clock.

One model, two clocks: :class:`Simulation` runs on a ``simpy.Environment``
(virtual time, as fast as possible) or a ``simpy.rt.RealtimeEnvironment``
(``factor = 1 / speedup``, ``strict=False``) for a live demo. Behaviour is
plain generator functions; a higher route revision is ``process.interrupt(route)``.

Messages from the dispatcher arrive on a transport thread and are handed in
through a thread-safe queue; only the driver thread (the one in
:meth:`Simulation.run`) touches the model. In virtual time, while a request to
the dispatcher is outstanding (a task whose routes have not come, a finished
task whose ``done`` status has not come) the clock does not advance: the driver
blocks on the queue (at most ``reply_timeout_s`` of wall time per wait,
else :class:`DispatcherTimeout`; a ``stop`` event ends the wait), so results do
not depend on wall speed.

Every random draw comes from one seeded ``numpy.random.Generator``, drawn in
event order: the same seed and the same dispatcher answers give the same
report, number for number.

A truck drives any task whose two legs it is sent, as a real truck would, also
one this mine control did not issue (a *foreign* task: an operator's unnamed
HaulTask the dispatcher gave to a sim truck). It loads at the known shovel
nearest to where the ``to_origin`` leg ends and dumps at the known dump
nearest to where the haul ends (see :meth:`Simulation.station_near`), and its
load is recorded apart (``SimResult.foreign``), not in the feeds' tonnes. The
sim does not wait for a foreign task's ``done``: it does not track the task,
and in virtual time an outstanding wait would hold the clock. Such a run is
not reproducible (when the dispatcher hands the task over depends on wall
time). In named mode the sim's own task for a truck the dispatcher is handing
a foreign task is refused ``conflict`` (a failed task); the virtual clock then
waits up to :data:`FOREIGN_HOLD_S` for the foreign routes, and the truck's
next own task is issued when it is free again.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, Literal

import numpy as np
import simpy
import simpy.rt

from dispatcher.protocol import (
    ErrorCode,
    HaulTask,
    Header,
    Point,
    Route,
    TaskStatus,
    TripReport,
    TruckState,
    TruckStatus,
)
from fleet_sim.config import Feed, ShiftPlan, StationSpec, TruckSpec
from fleet_sim.kinematics import LegTimes, leg_times
from fleet_sim.link import DispatchLink, Incoming, RouteIn, StatusIn
from fleet_sim.records import DumpRecord, PathUse, ServiceRecord, SimResult, TripRecord
from planner.vehicle import VehicleProfile

__all__ = ["DispatcherTimeout", "Simulation"]

log = logging.getLogger(__name__)

STOP_POLL_S = 0.2
"""Wall seconds between the driver's looks at the ``stop`` event and at unanswered tasks
while it waits (the real-time clock, an answer from the dispatcher)."""

RESEND_S = 2.0
"""Wall seconds without a word from the dispatcher on an outstanding task (no routes yet,
or no ``done``) after which mine control sends it again: a task id is idempotent, so a
repeat either reaches a dispatcher that lost it (a put during its restart) or makes it
publish the task's latest status again (a ``done`` sent while this session was cut off)."""

FOREIGN_HOLD_S = 2.0
"""Wall seconds the virtual clock waits for the routes of a task this mine control did not
issue, once the dispatcher refused an own task for a truck the sim has idle as busy
(``conflict``): it is handing the truck a foreign task. Without routes by then the clock
goes on (the truck may be held by a task of an earlier run: see docs/FLEET_SIM.md)."""

EPOCH = datetime(2026, 1, 1, tzinfo=UTC)
"""Default wall-clock stamp of sim time 0 (headers carry ``start_time + now``)."""


class DispatcherTimeout(RuntimeError):
    """The dispatcher did not answer an outstanding request within ``reply_timeout_s``."""


@dataclass
class _TaskInfo:
    task: HaulTask
    feed: Feed
    truck_id: str | None = None


class _Station:
    def __init__(self, env: simpy.Environment, spec: StationSpec) -> None:
        self.spec = spec
        self.resource = simpy.Resource(env, capacity=1)


Kind = Literal["shovel", "dump"]


class _Truck:
    """One truck's state and process."""

    def __init__(self, sim: Simulation, spec: TruckSpec) -> None:
        self.sim = sim
        self.spec = spec
        self.id = spec.truck_id
        self.pos: tuple[float, float, float] = tuple(map(float, spec.start))  # type: ignore[assignment]
        self.status: TruckStatus = "idle"
        self.loaded = False
        self.task_id: str | None = None
        self.route: Route | None = None  # the route being driven
        self.drive: LegTimes | None = None
        self.drive_t0 = 0.0
        self.latest: dict[str, Route] = {}  # newest revision seen per route_id
        self.driven: set[str] = set()  # route ids already driven to the end
        self.legs: dict[str, dict[str, Route]] = {}  # task_id -> leg -> route, not started
        self.ready: list[str] = []  # tasks with both legs, in arrival order
        self.wake: simpy.Event | None = None
        self.seq = 0
        self.status_since = 0.0
        self.status_s: dict[str, float] = {}  # sim time spent per status, closed intervals
        self.proc = sim.env.process(self._run())

    # -- messages ---------------------------------------------------------------------
    def on_route(self, route: Route) -> None:
        rid = route.route_id
        if route.truck_id is not None and route.truck_id != self.id:
            self.sim.ignore(route, self.id, f"it is for truck {route.truck_id}")
            return
        if not route.waypoints:
            self.sim.ignore(route, self.id, "it has no waypoints")
            return
        if route.task_id is None or route.leg is None:
            self.sim.ignore(route, self.id, "it is not a task leg (no task_id or leg)")
            return
        known = self.latest.get(rid)
        if known is not None and route.revision <= known.revision:
            self.sim.ignore(route, self.id, f"stale revision {route.revision} "
                                            f"(have {known.revision})")
            return
        if rid in self.driven:
            self.sim.ignore(route, self.id, "that leg has been driven already")
            return
        self.latest[rid] = route
        if self.route is not None and self.route.route_id == rid:
            log.info("truck %s: route %s rev %d replaces rev %d mid-trip (task %s)", self.id,
                     rid, route.revision, self.route.revision, route.task_id)
            self.proc.interrupt(route)
            return
        if route.task_id == self.task_id:
            return  # a later leg of the task under way: _drive reads self.latest
        legs = self.legs.setdefault(route.task_id, {})
        fresh = route.leg not in legs
        legs[route.leg] = route
        if fresh and len(legs) == 2:
            self.ready.append(route.task_id)
            self.sim.routes_arrived(route.task_id, self.id, legs)
            if self.wake is not None and not self.wake.triggered:
                self.wake.succeed()
                self.sim.trucks_waiting -= 1

    # -- state ------------------------------------------------------------------------
    def state(self) -> TruckState:
        now = self.sim.env.now
        speed, progress = 0.0, 0.0
        pos = self.pos
        if self.drive is not None and self.route is not None:
            pos, speed, dist = self.drive.sample(now - self.drive_t0)
            length = self.drive.length_m
            progress = min(1.0, dist / length) if length > 0 else 1.0
        self.seq += 1
        return TruckState(
            header=self.sim.header(self.id, self.seq), truck_id=self.id, x=pos[0], y=pos[1],
            z=pos[2], speed_mps=speed, status=self.status, loaded=self.loaded,
            payload_t=self.spec.payload_t if self.loaded else 0.0, task_id=self.task_id,
            route_id=self.route.route_id if self.route else None,
            revision=self.route.revision if self.route else None, progress=progress)

    def set_status(self, status: TruckStatus) -> None:
        now = self.sim.env.now
        self.status_s[self.status] = self.status_s.get(self.status, 0.0) + now - self.status_since
        self.status, self.status_since = status, now
        self.sim.link.publish_state(self.state())

    @property
    def awaiting_work(self) -> bool:
        """Idle and waiting for a task with both legs (parked trucks too)."""
        return self.wake is not None and not self.ready

    def time_in_status(self, until: float) -> dict[str, float]:
        """Sim seconds spent in each status from 0 to ``until`` (the open interval closed)."""
        out = dict(self.status_s)
        out[self.status] = out.get(self.status, 0.0) + max(0.0, until - self.status_since)
        return out

    # -- behaviour --------------------------------------------------------------------
    def _run(self) -> Any:
        sim, env = self.sim, self.sim.env
        while True:
            while not self.ready:
                self.wake = env.event()
                sim.trucks_waiting += 1  # until on_route wakes it
                yield self.wake
            self.wake = None
            task_id = self.ready.pop(0)
            legs = self.legs.pop(task_id)
            info = sim.tasks.get(task_id)
            if info is None:
                yield from self._foreign(task_id, legs)
                continue
            rec = yield from self._cycle(task_id, legs, info)
            sim.dumps.append(rec)
            sim.control_delivered(info, self.spec.payload_t)
            self.set_status("idle")
            yield sim.task_done(task_id)
            sim.truck_free(self)

    def _foreign(self, task_id: str, legs: dict[str, Route]) -> Any:
        """Drive a task this mine control did not issue; record it apart; no ``done`` awaited.

        The dispatcher sees the same states and TripReports as for an own task,
        so it marks the task done on the idle state published at the end.
        """
        log.info("truck %s: task %s is not one this mine control issued; driving it "
                 "(foreign task)", self.id, task_id)
        rec = yield from self._cycle(task_id, legs, None)
        self.sim.foreign.append(rec)
        self.set_status("idle")
        self.sim.foreign_done(self)

    def _cycle(self, task_id: str, legs: dict[str, Route], info: _TaskInfo | None) -> Any:
        """Drive to the origin, queue and load, haul, queue and dump; return the DumpRecord.

        The stations are the feed's for an own task (``info``), else the nearest
        known ones to where each leg ends, chosen on arrival.
        """
        env = self.sim.env
        self.task_id = task_id
        depart = env.now
        empty_s = yield from self._drive(legs["to_origin"].route_id, loaded=False)
        shovel = self._station(info, "shovel")
        q_shovel, load_s = yield from self._serve(shovel, "loading")
        self.loaded = True
        haul_s = yield from self._drive(legs["haul"].route_id, loaded=True)
        dump = self._station(info, "dump")
        q_dump, dump_s = yield from self._serve(dump, "dumping")
        self.loaded = False
        self.task_id = None
        names = ((info.feed.shovel, info.feed.destination) if info is not None
                 else (shovel.spec.name, dump.spec.name))
        return DumpRecord(self.id, task_id, *names, self.spec.payload_t, env.now, q_shovel,
                          load_s, q_dump, dump_s, depart, empty_s, haul_s)

    def _station(self, info: _TaskInfo | None, kind: Kind) -> _Station:
        if info is None:
            return self.sim.station_near(self.pos, kind, self.id, self.task_id)
        return self.sim.stations_for(info.feed.shovel if kind == "shovel"
                                     else info.feed.destination, kind)

    def _serve(self, station: _Station, status: TruckStatus) -> Any:
        """Queue at ``station`` (one truck at a time), be served; return (queue_s, service_s)."""
        env = self.sim.env
        q0 = env.now
        self.set_status("queued")
        with station.resource.request() as req:
            yield req
            queued = env.now - q0
            service = station.spec.service_time_s(self.spec.payload_t, self.sim.rng)
            self.set_status(status)
            self.sim.services.append(ServiceRecord(station.spec.name, station.spec.kind, self.id,
                                                   env.now, env.now + service))
            yield env.timeout(service)
        return queued, service

    def _drive(self, route_id: str, *, loaded: bool) -> Any:
        """Drive the newest revision of ``route_id`` (re-routing on interrupts); return the
        travel time."""
        env = self.sim.env
        route = self.latest[route_id]
        depart, first_eta, replans = env.now, route.eta_s, 0
        self.set_status("hauling" if loaded else "to_origin")
        length = 0.0
        while True:
            lt = self.sim.leg_times(route.waypoints, self.pos, self.spec.profile(loaded))
            self.route, self.drive, self.drive_t0 = route, lt, env.now
            try:
                yield env.timeout(lt.total_s)
                length += lt.length_m
                break
            except simpy.Interrupt as intr:
                self.pos, _, driven = lt.sample(env.now - self.drive_t0)
                length += driven
                assert isinstance(intr.cause, Route)  # only on_route interrupts a truck
                route = intr.cause
                replans += 1
                self.sim.link.publish_state(self.state())
        end = route.waypoints[-1]
        self.pos = (float(end[0]), float(end[1]), float(end[2]))
        self.route, self.drive = None, None
        self.driven.add(route_id)
        self.sim.path_used(route.waypoints, loaded)
        trip = TripRecord(self.id, route.task_id or "", route.route_id, route.revision,
                          route.leg or "", loaded, depart, env.now, first_eta, env.now - depart,
                          length, replans)
        self.sim.trips.append(trip)
        self.seq += 1
        self.sim.link.publish_trip(TripReport(
            header=self.sim.header(self.id, self.seq), truck_id=self.id,
            route_id=route.route_id, revision=route.revision, task_id=route.task_id,
            leg=route.leg, loaded=loaded, planned_eta_s=first_eta,
            travel_time_s=trip.travel_time_s, length_m=length))
        return trip.travel_time_s


class Simulation:
    """A shift of trucks, shovels and dumps against a dispatcher reached through ``link``.

    Parameters
    ----------
    trucks
        The fleet (ids must be in the dispatcher's site fleet).
    plan
        Feeds, station specs, task mode, state period.
    link
        The dispatcher boundary; :meth:`run` starts and closes it.
    seed
        Seed of the one ``numpy.random.Generator`` every random draw comes from.
    speedup
        None: virtual time. A number N: paced at N times real time.
    run_id
        Prefix of the task ids (the dispatcher keeps task ids for idempotency:
        use a fresh one per run against a long-lived dispatcher).
    reply_timeout_s
        Wall seconds to wait for an outstanding dispatcher answer (virtual time).
    start_time
        UTC stamp of sim time 0 in message headers.
    """

    def __init__(self, trucks: Sequence[TruckSpec], plan: ShiftPlan, link: DispatchLink, *,
                 seed: int | None = None, speedup: float | None = None, run_id: str = "sim",
                 reply_timeout_s: float = 15.0, start_time: datetime = EPOCH) -> None:
        if not trucks:
            raise ValueError("a simulation needs at least one truck")
        ids = [t.truck_id for t in trucks]
        if len(set(ids)) != len(ids):
            raise ValueError("truck ids must be unique")
        self.env: simpy.Environment = (simpy.Environment() if speedup is None else
                                       simpy.rt.RealtimeEnvironment(factor=1.0 / speedup,
                                                                    strict=False))
        self.speedup = speedup
        self.plan = plan
        self.link = link
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.run_id = run_id
        self.reply_timeout_s = reply_timeout_s
        self.start_time = start_time
        self.inbox: queue.SimpleQueue[Incoming] = queue.SimpleQueue()
        self._stamp_at, self._stamp = 0.0, start_time
        self.stations: dict[str, _Station] = {}
        self.tasks: dict[str, _TaskInfo] = {}
        self.trips: list[TripRecord] = []
        self.dumps: list[DumpRecord] = []
        self.foreign: list[DumpRecord] = []  # loads of tasks this mine control did not issue
        # where stations are (world m), learnt from own tasks' routes: kind -> name -> point
        self._station_points: dict[Kind, dict[str, tuple[float, float, float]]] = {
            "shovel": {}, "dump": {}}
        self.services: list[ServiceRecord] = []
        self._paths: dict[tuple[Any, Any, bool], list[Any]] = {}
        self._legs: dict[tuple[tuple[tuple[float, float, float], ...],
                               tuple[float, float, float], VehicleProfile], LegTimes] = {}
        self.failed_tasks = 0
        self._retries: dict[str, int] = {}  # truck -> retries of failed own tasks scheduled
        self._holds: dict[str, float] = {}  # truck -> wall deadline for foreign routes to it
        self.trucks_waiting = 0  # trucks idle and waiting for a task with both legs
        self._held_in_vain: set[str] = set()  # trucks whose last hold ended without routes
        self._awaiting_routes: set[str] = set()
        self._heard: dict[str, float] = {}  # outstanding task -> wall time it was last heard of
        self._done_events: dict[str, simpy.Event] = {}
        self._done: set[str] = set()
        self._counter = 0
        self._delivered = {f: 0.0 for f in plan.feeds}
        self._inflight = {f: 0 for f in plan.feeds}
        self.trucks = {t.truck_id: _Truck(self, t) for t in trucks}
        self.env.process(self._start())
        if self.link.periodic_states:
            self.env.process(self._reporter())

    # -- helpers ----------------------------------------------------------------------
    def header(self, sender: str, seq: int) -> Header:
        now = float(self.env.now)
        if now != self._stamp_at:  # many messages share a sim time (the periodic states)
            self._stamp_at, self._stamp = now, self.start_time + timedelta(seconds=now)
        return Header(sender=sender, seq=seq, stamp=self._stamp)

    def leg_times(self, waypoints: tuple[tuple[float, float, float], ...],
                  pos: tuple[float, float, float], profile: VehicleProfile) -> LegTimes:
        """:func:`~fleet_sim.kinematics.leg_times` of driving from ``pos`` along ``waypoints``.

        A connector step from ``pos`` to the first waypoint is prepended when
        they differ (by more than 1 nm on an axis). Results are memoised by the
        waypoints (their values: a route from the bus is a new object each time,
        and a shift drives the same few routes again and again), start point and
        profile, at most 256 of them.
        """
        key = (waypoints, pos, profile)
        hit = self._legs.get(key)
        if hit is not None:
            return hit
        first = waypoints[0]
        if any(abs(float(a) - b) > 1e-9 for a, b in zip(first, pos, strict=True)):
            pts: Sequence[Sequence[float]] = (pos, *waypoints)  # drive to the route's start
        else:
            pts = waypoints
        lt = leg_times(pts, profile)
        if len(self._legs) >= 256:  # bounded: a long shift with re-plans sees many routes
            self._legs.clear()
        self._legs[key] = lt
        return lt

    def path_used(self, waypoints: tuple[tuple[float, float, float], ...], loaded: bool) -> None:
        """Count a finished leg for the routes plot (by its end points and load state)."""
        key = (tuple(waypoints[0]), tuple(waypoints[-1]), loaded)
        entry = self._paths.get(key)
        if entry is None:
            self._paths[key] = [waypoints, 1]
        else:
            entry[1] += 1

    def stations_for(self, name: str, kind: Kind) -> _Station:
        st = self.stations.get(name)
        if st is None:
            st = self.stations[name] = _Station(self.env, self.plan.station(name, kind))
        return st

    def station_near(self, point: tuple[float, float, float], kind: Kind, truck_id: str,
                     task_id: str | None) -> _Station:
        """The known station of ``kind`` horizontally nearest to ``point`` (for a foreign task).

        Notes
        -----
        A station's place is learnt from this mine control's own tasks: where
        their ``to_origin`` legs (shovels) and hauls (dumps) end, from the
        first routes received. So only the plan's feeds' stations can be
        known, and only once a task for them has been routed. There is no
        distance limit: a foreign load far from every shovel still queues at
        the nearest one. With no station of that kind known, the truck is
        served at once (a station of its own, ``(no shovel)`` or ``(no dump)``:
        no queue) in the plan's default time for that kind (a shovel's
        ``ceil(payload / 40) * 30 s``, 60 s at a dump), said in a log line.
        """
        known = self._station_points[kind]
        if not known:
            spec = self.plan.station(f"(no {kind})", kind)
            log.warning("truck %s: task %s: no %s station known near (%.1f, %.1f); served "
                        "with no queue in the default time", truck_id, task_id, kind,
                        point[0], point[1])
            return _Station(self.env, spec)
        name = min(known, key=lambda n: (known[n][0] - point[0]) ** 2
                   + (known[n][1] - point[1]) ** 2)
        return self.stations_for(name, kind)

    def _learn_stations(self, feed: Feed, legs: dict[str, Route]) -> None:
        """Note where the feed's shovel and dump are: where its first routes to them end."""
        ends: tuple[tuple[Kind, str, str], ...] = (("shovel", feed.shovel, "to_origin"),
                                                   ("dump", feed.destination, "haul"))
        for kind, name, leg in ends:
            x, y, z = legs[leg].waypoints[-1]
            self._station_points[kind].setdefault(name, (float(x), float(y), float(z)))

    def ignore(self, route: Route, truck_id: str, why: str) -> None:
        log.warning("truck %s: route %s rev %d (task %s) ignored: %s", truck_id, route.route_id,
                    route.revision, route.task_id, why)

    @property
    def outstanding(self) -> int:
        """Requests to the dispatcher not yet answered (virtual time waits for them).

        In dispatcher mode an own task awaiting routes counts only while some
        truck waits for work: the dispatcher gives an unnamed task to a free
        truck only, and with every truck busy (one of them on a foreign task,
        the only way it happens) waiting would hold the clock for ever. Without
        foreign tasks there is always a waiting truck per such task, so this
        changes nothing. A truck held for foreign routes (:data:`FOREIGN_HOLD_S`)
        counts too.
        """
        routes = len(self._awaiting_routes)
        if routes and self.plan.mode == "dispatcher":
            routes = min(routes, self.trucks_waiting)
        return routes + len(self._done_events) + len(self._holds)

    # -- mine control -----------------------------------------------------------------
    def _start(self) -> Any:
        for truck in self.trucks.values():
            self.link.publish_state(truck.state())
        for truck in self.trucks.values():
            self.truck_free(truck)
        yield self.env.timeout(0)

    def _pick_feed(self) -> Feed | None:
        """The open feed with the fewest trucks on it (ties: plan order)."""
        open_ = [f for f in self.plan.feeds
                 if f.target_t is None or self._delivered[f] < f.target_t]
        return min(open_, key=lambda f: self._inflight[f]) if open_ else None

    def truck_free(self, truck: _Truck) -> None:
        """Issue the next HaulTask for ``truck`` (named mode) or for whoever is free."""
        feed = self._pick_feed()
        if feed is None:
            log.info("truck %s: every feed has reached its target; parked", truck.id)
            return
        self._counter += 1
        task_id = f"{self.run_id}-{self._counter:05d}"
        named = self.plan.mode == "named"
        task = HaulTask(task_id=task_id, origin=Point(location=feed.shovel),
                        destination=Point(location=feed.destination),
                        truck_id=truck.id if named else None,
                        payload_t=truck.spec.payload_t)
        self.tasks[task_id] = _TaskInfo(task, feed, truck.id if named else None)
        self._inflight[feed] += 1
        self._awaiting_routes.add(task_id)
        log.info("task %s: %s -> %s for %s at t=%.1f s", task_id, feed.shovel, feed.destination,
                 truck.id if named else "any truck", self.env.now)
        self._heard[task_id] = time.monotonic()
        self.link.send_task(task)

    def _resend_unanswered(self) -> None:
        """Send again each outstanding task not heard of for :data:`RESEND_S` (driver thread)."""
        now = time.monotonic()
        for task_id in (*self._awaiting_routes, *self._done_events):
            if now - self._heard.get(task_id, now) >= RESEND_S:
                self._heard[task_id] = now
                log.info("task %s: no word from the dispatcher for %.0f s; sent again",
                         task_id, RESEND_S)
                self.link.send_task(self.tasks[task_id].task)

    def _own_tasks_waiting(self, truck: _Truck) -> int:
        """Own tasks issued and not yet routed (or failed, a retry scheduled) that ``truck``
        could take: named for it (named mode), or any (dispatcher mode)."""
        if self.plan.mode == "named":
            return (sum(self.tasks[t].task.truck_id == truck.id for t in self._awaiting_routes)
                    + self._retries.get(truck.id, 0))
        return len(self._awaiting_routes) + sum(self._retries.values())

    def foreign_done(self, truck: _Truck) -> None:
        """``truck`` has dumped a foreign task's load: issue it an own task unless one is due.

        Notes
        -----
        Each truck has one own task in flight, issued when it last came free;
        a foreign task took the truck while that one waited. In named mode it
        was refused ``conflict`` (the truck was busy) and its retry comes within
        ``retry_s``, so the truck may stand idle that long. In dispatcher mode
        it waits in the dispatcher's queue (or went to another truck, whose own
        task waits instead). So a new own task is issued only when fewer own
        tasks wait (:meth:`_own_tasks_waiting`) than trucks wait for work,
        this one included: the own tasks in flight stay one per truck. A truck
        that already has its next task (routed while it drove the foreign one)
        gets none now: after that task it asks as usual.
        """
        if truck.ready:  # its next task came while it drove this one; decide after that one
            return
        takers = 1 if self.plan.mode == "named" else 1 + sum(
            t.awaiting_work for t in self.trucks.values() if t is not truck)
        waiting = self._own_tasks_waiting(truck)
        if waiting < takers:
            self.truck_free(truck)
        else:
            log.info("truck %s: free after a foreign task; %d own task(s) already wait for "
                     "%d truck(s)", truck.id, waiting, takers)

    def control_delivered(self, info: _TaskInfo, tonnes: float) -> None:
        self._delivered[info.feed] += tonnes
        self._inflight[info.feed] -= 1

    def _hold_for_foreign(self, truck: _Truck) -> None:
        """The dispatcher refused an own task for ``truck`` as busy (named mode) while the sim
        has it idle: it is handing the truck a task this mine control did not issue. In
        virtual time, hold the clock for its routes, at most :data:`FOREIGN_HOLD_S` of wall
        time, and not again for this truck until it has had routes (a truck held by an
        earlier run's task would cost that much on every retry)."""
        if self.speedup is not None or not truck.awaiting_work or truck.id in self._held_in_vain:
            return
        log.info("truck %s: busy in the dispatcher, idle here: waiting up to %g s for a task "
                 "this mine control did not issue", truck.id, FOREIGN_HOLD_S)
        self._holds[truck.id] = time.monotonic() + min(FOREIGN_HOLD_S, self.reply_timeout_s / 2)

    def _end_holds(self) -> None:
        """Let the clock go on past each hold whose wall time is up (driver thread)."""
        now = time.monotonic()
        for truck_id, deadline in list(self._holds.items()):
            if now >= deadline:
                del self._holds[truck_id]
                self._held_in_vain.add(truck_id)
                log.info("truck %s: no routes came for it; the clock goes on", truck_id)

    def routes_arrived(self, task_id: str, truck_id: str, legs: dict[str, Route]) -> None:
        self._holds.pop(truck_id, None)
        self._held_in_vain.discard(truck_id)
        self._awaiting_routes.discard(task_id)
        info = self.tasks.get(task_id)
        if info is not None:
            info.truck_id = truck_id
            self._learn_stations(info.feed, legs)

    def task_done(self, task_id: str) -> simpy.Event:
        """An event that fires once the dispatcher has said the task is ``done``."""
        ev = self.env.event()
        if task_id in self._done:
            ev.succeed()
        else:
            self._done_events[task_id] = ev
        return ev

    def _retry(self, truck: _Truck) -> Any:
        """Issue a failed task's successor after ``retry_s``; in named mode, not for a truck
        busy meanwhile (with a foreign task: :meth:`foreign_done` issues its next)."""
        yield self.env.timeout(self.plan.retry_s)
        self._retries[truck.id] -= 1
        if self.plan.mode == "named" and not truck.awaiting_work:
            log.info("truck %s: busy with a task this mine control did not issue; its next "
                     "task is issued when it is free", truck.id)
            return
        self.truck_free(truck)

    def _on_status(self, status: TaskStatus) -> None:
        info = self.tasks.get(status.task_id)
        if info is None:
            return  # another client's task
        if status.status == "done":
            self._done.add(status.task_id)
            self._heard.pop(status.task_id, None)
            ev = self._done_events.pop(status.task_id, None)
            if ev is not None:
                ev.succeed()
        elif status.status == "failed" and status.task_id in self._awaiting_routes:
            self._awaiting_routes.discard(status.task_id)
            self._inflight[info.feed] -= 1
            self.failed_tasks += 1
            err = status.error
            log.warning("task %s failed: %s %s; retrying in %.0f s", status.task_id,
                        err.code.value if err else "?", err.message if err else "",
                        self.plan.retry_s)
            truck = self.trucks.get(info.task.truck_id or "") or next(iter(self.trucks.values()))
            self._retries[truck.id] = self._retries.get(truck.id, 0) + 1
            self.env.process(self._retry(truck))
            if err is not None and err.code == ErrorCode.CONFLICT and err.field == "truck_id" \
                    and info.task.truck_id is not None:
                self._hold_for_foreign(truck)

    def handle(self, msg: Incoming) -> None:
        """Apply one dispatcher message to the model (driver thread only)."""
        task_id = msg.route.task_id if isinstance(msg, RouteIn) else msg.status.task_id
        if task_id in self._heard:
            self._heard[task_id] = time.monotonic()
        if isinstance(msg, RouteIn):
            truck = self.trucks.get(msg.truck_id)
            if truck is None:
                self.ignore(msg.route, msg.truck_id, "no such truck in this simulation")
            else:
                truck.on_route(msg.route)
        elif isinstance(msg, StatusIn):
            self._on_status(msg.status)

    def _reporter(self) -> Any:
        period = self.plan.state_period_s
        while True:
            yield self.env.timeout(period)
            for truck in self.trucks.values():
                self.link.publish_state(truck.state())

    # -- drivers ----------------------------------------------------------------------
    def run(self, duration_s: float, *, progress: Callable[[float], None] | None = None,
            stop: threading.Event | None = None) -> SimResult:
        """Run the shift for ``duration_s`` sim seconds; ``progress(now)`` after each event.

        If ``stop`` is set during the run, the shift ends at the sim time
        reached (checked between events, and at least every ``STOP_POLL_S`` of
        wall time in real time or while waiting for the dispatcher) and the
        result covers ``[0, that time]``.
        """
        if duration_s <= 0:
            raise ValueError("duration_s must be > 0")
        self.link.start(list(self.trucks), self.inbox.put)
        try:
            if self.speedup is None:
                end = self._run_virtual(duration_s, progress, stop)
            else:
                end = self._run_realtime(duration_s, progress, stop)
        finally:
            self.link.close()
        return SimResult(
            duration_s=end, seed=self.seed, truck_ids=tuple(self.trucks),
            trips=tuple(self.trips), dumps=tuple(self.dumps), failed_tasks=self.failed_tasks,
            foreign=tuple(self.foreign),
            services=tuple(self.services),
            status_s={t.id: t.time_in_status(end) for t in self.trucks.values()},
            shovels=tuple(dict.fromkeys(f.shovel for f in self.plan.feeds)),
            paths=tuple(PathUse(tuple(w), loaded, n)
                        for (_, _, loaded), (w, n) in self._paths.items()))

    def _drain(self) -> None:
        while True:
            try:
                msg = self.inbox.get_nowait()
            except queue.Empty:
                return
            self.handle(msg)

    def _run_virtual(self, until: float, progress: Callable[[float], None] | None,
                     stop: threading.Event | None) -> float:
        env = self.env
        while True:
            if stop is not None and stop.is_set():
                return float(env.now)
            self._drain()
            if self.outstanding:
                msg = self._answer(stop)
                if msg is not None:
                    self.handle(msg)
                continue
            if env.peek() > until:
                return until
            env.step()
            if progress is not None:
                progress(float(env.now))

    def _answer(self, stop: threading.Event | None) -> Incoming | None:
        """The next message from the dispatcher; None once ``stop`` is set or nothing is
        outstanding any more (a hold for foreign routes ended; looked at every ``STOP_POLL_S``).

        Raises
        ------
        DispatcherTimeout
            Nothing came within ``reply_timeout_s``.
        """
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                return self.inbox.get(timeout=max(0.0, min(left, STOP_POLL_S)))
            except queue.Empty:
                self._resend_unanswered()
                self._end_holds()
                if (stop is not None and stop.is_set()) or not self.outstanding:
                    return None
                if time.monotonic() >= deadline:
                    raise DispatcherTimeout(
                        f"no answer from the dispatcher within {self.reply_timeout_s:g} s: "
                        f"tasks without routes {sorted(self._awaiting_routes)}, without "
                        f"'done' {sorted(self._done_events)}, trucks held for foreign "
                        f"routes {sorted(self._holds)} (sim t={self.env.now:.1f} s)"
                    ) from None

    def _run_realtime(self, until: float, progress: Callable[[float], None] | None,
                      stop: threading.Event | None) -> float:
        env = self.env
        assert isinstance(env, simpy.rt.RealtimeEnvironment)

        def sim_now() -> float:
            return float(env.env_start + (time.monotonic() - env.real_start) / env.factor)

        env.sync()
        while env.now < until:
            if stop is not None and stop.is_set():
                target = min(sim_now(), until)
                if target > env.now:
                    env.run(until=target)  # the model up to the wall clock, then stop
                return float(env.now)
            t_next = min(env.peek(), until)
            wait = (t_next - sim_now()) * env.factor
            poll = min(wait, STOP_POLL_S)
            self._resend_unanswered()
            try:
                msg = self.inbox.get(timeout=poll) if poll > 0 else None
            except queue.Empty:
                msg = None
            if msg is None:
                if poll < wait:
                    continue  # woke up to look at ``stop``; the next event is not due yet
                if env.peek() > until:
                    break
                env.step()
                if progress is not None:
                    progress(float(env.now))
                continue
            target = min(sim_now(), until)
            if target > env.now:
                env.run(until=target)  # catch the model up to the wall clock
            self.handle(msg)
        return until
