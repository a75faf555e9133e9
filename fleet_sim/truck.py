"""The trucks: each one's simpy process and the routes it is sent, and what they share.

A :class:`Truck` takes the Routes the dispatcher sends it (:meth:`Truck.on_route`:
stale, misaddressed and already-driven ones are logged and ignored), and once
it has both legs of a task drives them: to the shovel empty, queue and load,
haul loaded, queue and dump, at the planner's slope speeds
(:func:`~fleet_sim.kinematics.leg_times`). It publishes a TruckState on every
status change and a TripReport at the end of every leg. A higher revision of
the route being driven is ``process.interrupt(route)``: the truck drives on
from where it is. A revision marked ``cancelled`` (an operator cancelled the
task) stops the truck where it is, queued or at a station too: it drops the
task (keeping a load it has) and is free for the next one
(:meth:`TaskDesk.truck_free`, or :meth:`TaskDesk.foreign_done` for a foreign task).

What a truck needs of mine control is the small :class:`TaskDesk` (is a task
one it issued, and for which feed; a load delivered; the event of a task's
``done``; "this truck is free"), so this module does not know how tasks are
issued, resent or retried (:mod:`fleet_sim.control`). A task the desk did not
issue (a *foreign* task) is driven like an own one, at the known stations
nearest to where its legs end (:meth:`fleet_sim.stations.Stations.near`); its
load is recorded apart and no ``done`` is awaited for it.

:class:`Fleet` holds what the trucks share: the clock, the one random
generator, the link, the stations, the records of what they did (trips,
services, own and foreign loads, paths driven), the header stamp and the
leg-times memo, and the count of trucks waiting for work.

Notes
-----
Only the driver thread may call into a truck. ``state()`` and ``set_status``
are the hot path of a shift (one per status change, and one per truck every
state period with periodic states): keep them free of numpy scalars and of
extra validation.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any, Protocol

import numpy as np
import simpy

from dispatcher.protocol import (
    Clearance,
    Header,
    Route,
    RouteSpan,
    TripReport,
    TruckState,
    TruckStatus,
)
from fleet_sim.config import Feed, TruckSpec
from fleet_sim.kinematics import LegTimes, leg_times
from fleet_sim.link import DispatchLink
from fleet_sim.records import (
    DumpRecord,
    PathUse,
    ServiceRecord,
    TraceRow,
    TripRecord,
    WaitRecord,
)
from fleet_sim.stations import Kind, Place, Station, Stations
from planner.vehicle import VehicleProfile

__all__ = ["Fleet", "TaskDesk", "Truck", "ignore_route"]

log = logging.getLogger(__name__)

Waypoints = tuple[tuple[float, float, float], ...]
REPORT_M = 50.0
"""With traffic, a driving truck reports its state every this many metres (so those behind
it are cleared on as it goes), besides where its clearance ends."""

_DRIVING = ("to_origin", "hauling")

Limits = tuple[float | None, ...] | None
"""A route's speed limit per step in m/s (None: none; the whole: no limits)."""


def ignore_route(route: Route, truck_id: str, why: str) -> None:
    """Log that ``route`` (sent to ``truck_id``) is ignored, and why."""
    log.warning("truck %s: route %s rev %d (task %s) ignored: %s", truck_id, route.route_id,
                route.revision, route.task_id, why)


class TaskDesk(Protocol):
    """Mine control as a truck sees it (:class:`fleet_sim.control.MineControl`)."""

    def own_feed(self, task_id: str) -> Feed | None:
        """The feed of a task this mine control issued; None for any other (foreign) task."""

    def routes_arrived(self, task_id: str, truck_id: str) -> None:
        """Both legs of ``task_id`` have come to ``truck_id``."""

    def delivered(self, task_id: str, tonnes: float) -> None:
        """The load of own task ``task_id`` is dumped."""

    def task_done(self, task_id: str) -> simpy.Event:
        """An event that fires once the dispatcher has said the task is ``done``."""

    def truck_free(self, truck: Truck) -> None:
        """``truck`` has finished an own task (its ``done`` came): issue the next."""

    def foreign_done(self, truck: Truck) -> None:
        """``truck`` has dumped a foreign task's load."""


class Fleet:
    """The trucks and what they share; :meth:`add` makes each truck and starts its process.

    Parameters
    ----------
    env
        The one clock.
    rng
        The one random generator (service times with jitter, drawn in event order).
    link
        Where the trucks' states and TripReports go.
    stations
        The shovels and dumps they queue at.
    start_time
        UTC stamp of sim time 0 in message headers.
    """

    def __init__(self, env: simpy.Environment, rng: np.random.Generator, link: DispatchLink,
                 stations: Stations, start_time: datetime, *, traffic: bool = False) -> None:
        self.env = env
        self.rng = rng
        self.link = link
        self.stations = stations
        self.start_time = start_time
        self.trucks: dict[str, Truck] = {}
        self.waiting = 0  # trucks idle and waiting for a task with both legs
        self.trips: list[TripRecord] = []
        self.services: list[ServiceRecord] = []
        self.dumps: list[DumpRecord] = []  # loads of own tasks
        self.foreign: list[DumpRecord] = []  # loads of tasks this mine control did not issue
        self.cancelled: list[tuple[str, str, float]] = []  # (truck, task, sim time) stopped
        self._paths: dict[tuple[Any, Any, bool], list[Any]] = {}
        self._legs: dict[tuple[Waypoints, Place, VehicleProfile, Limits, float], LegTimes] = {}
        self._stamp_at, self._stamp = 0.0, start_time
        self.traffic = traffic  # trucks drive only as far as their clearances
        self.awaiting_clearance: set[str] = set()  # trucks whose report is not answered yet
        self.trace: list[TraceRow] = []  # with a trace period: positions over time
        self.deadlocks: set[frozenset[str]] = set()  # cycles of waits the dispatcher saw
        self.waits: list[WaitRecord] = []  # stands at the end of a clearance, closed
        self.hard_stops = 0  # clearances too short to brake for (traffic)
        self._to_wake: dict[str, Truck] = {}  # given work, to be woken in fleet order

    def add(self, spec: TruckSpec, desk: TaskDesk) -> Truck:
        """Make the truck of ``spec`` (its process starts at once) working for ``desk``."""
        truck = self.trucks[spec.truck_id] = Truck(self, desk, spec, len(self.trucks))
        return truck

    def to_wake(self, truck: Truck) -> bool:
        """Wake ``truck`` (it has work) with :meth:`wake_due`; False: it is to be woken already."""
        if truck.id in self._to_wake:
            return False
        self._to_wake[truck.id] = truck
        return True

    def wake_due(self) -> None:
        """Wake the trucks given work since the last call, in fleet order: the order their
        routes came in depends on the dispatcher's planner threads, and trucks set off at
        one sim instant must do so in the same order in every run (they may meet at a
        shovel, or at a clearance). The driver calls it before the clock moves on."""
        if not self._to_wake:
            return
        woken = sorted(self._to_wake.values(), key=lambda t: t.index)
        self._to_wake.clear()
        for truck in woken:
            if truck.wake is not None and not truck.wake.triggered:
                truck.wake.succeed()

    def publish_states(self) -> None:
        """Publish every truck's state, in fleet order."""
        for truck in self.trucks.values():
            self.link.publish_state(truck.state())

    def report_states(self, period_s: float) -> Any:
        """A process: publish every truck's state each ``period_s`` sim seconds."""
        while True:
            yield self.env.timeout(period_s)
            self.publish_states()

    def header(self, sender: str, seq: int) -> Header:
        """A message header stamped ``start_time + now``."""
        now = float(self.env.now)
        if now != self._stamp_at:  # many messages share a sim time (the periodic states)
            self._stamp_at, self._stamp = now, self.start_time + timedelta(seconds=now)
        return Header(sender=sender, seq=seq, stamp=self._stamp)

    def leg_times(self, waypoints: Waypoints, pos: Place, profile: VehicleProfile,
                  limits: Limits = None, v_start: float = 0.0) -> LegTimes:
        """:func:`~fleet_sim.kinematics.leg_times` of driving from ``pos`` along ``waypoints``,
        setting off at ``v_start``.

        ``limits`` are the route's speed limits per step (None: none). A connector
        step from ``pos`` to the first waypoint is prepended when they differ (by
        more than 1 nm on an axis), at the first step's limit. Results are memoised by the
        waypoints (their values: a route from the bus is a new object each time,
        and a shift drives the same few routes again and again), start point and
        profile (and start speed), at most 256 of them.
        """
        key = (waypoints, pos, profile, limits, v_start)
        hit = self._legs.get(key)
        if hit is not None:
            return hit
        first = waypoints[0]
        if any(abs(float(a) - b) > 1e-9 for a, b in zip(first, pos, strict=True)):
            pts: Sequence[Sequence[float]] = (pos, *waypoints)  # drive to the route's start
            if limits is not None:
                limits = (limits[0] if limits else None, *limits)
        else:
            pts = waypoints
        lt = leg_times(pts, profile, limits, v_start=v_start)
        if len(self._legs) >= 256:  # bounded: a long shift with re-plans sees many routes
            self._legs.clear()
        self._legs[key] = lt
        return lt

    def sample_trace(self, period_s: float) -> Any:
        """A process: every ``period_s`` sim seconds, one :data:`~fleet_sim.records.TraceRow`
        per truck (where it is, how fast, on which route and how far along it)."""
        while True:
            now = float(self.env.now)
            for truck in self.trucks.values():
                (x, y, z), speed, _, distance = truck.where()
                self.trace.append((now, truck.id, x, y, z, speed, truck.status,
                                   truck.route.route_id if truck.route else "", distance,
                                   *truck.on_road(distance)))
            yield self.env.timeout(period_s)

    def path_used(self, waypoints: Waypoints, loaded: bool) -> None:
        """Count a finished leg for the routes plot (by its end points and load state)."""
        key = (tuple(waypoints[0]), tuple(waypoints[-1]), loaded)
        entry = self._paths.get(key)
        if entry is None:
            self._paths[key] = [waypoints, 1]
        else:
            entry[1] += 1

    def paths(self) -> tuple[PathUse, ...]:
        """The distinct paths driven, in the order first driven, with their leg counts."""
        return tuple(PathUse(tuple(w), loaded, n)
                     for (_, _, loaded), (w, n) in self._paths.items())


class Truck:
    """One truck's state and process (made by :meth:`Fleet.add`)."""

    def __init__(self, fleet: Fleet, desk: TaskDesk, spec: TruckSpec, index: int = 0) -> None:
        self.fleet = fleet
        self.index = index  # its place in the fleet (the order trucks set off in at one time)
        self.desk = desk
        self.env = fleet.env
        self.spec = spec
        self.id = spec.truck_id
        self.pos: Place = tuple(map(float, spec.start))  # type: ignore[assignment]
        self.status: TruckStatus = "idle"
        self.loaded = False
        self.task_id: str | None = None
        self.last_task: str | None = None  # the last task whose load it dumped
        self.route: Route | None = None  # the route being driven
        self.leg: LegTimes | None = None  # the leg being driven, whole
        self.drive: LegTimes | None = None  # the motion under way: the leg, or a part of it
        self.drive_t0 = 0.0  # when that motion started
        self.drive_m = 0.0  # metres along the leg where it started
        self.latest: dict[str, Route] = {}  # newest revision seen per route_id
        self.driven: set[str] = set()  # route ids already driven to the end
        self.legs: dict[str, dict[str, Route]] = {}  # task_id -> leg -> route, not started
        self.ready: list[str] = []  # tasks with both legs, in arrival order
        self.wake: simpy.Event | None = None
        self.seq = 0
        self.offset_m = 0.0  # metres of the leg before the route's first waypoint (a connector)
        self.cleared: dict[tuple[str, int], float] = {}  # (route, revision) -> until_m
        self.spans: tuple[RouteSpan, ...] = ()  # of the latest clearance
        self.answer_seq: int | None = None  # the report a clearance must answer
        self.more: simpy.Event | None = None  # fires when the clearance grows
        self.waited_s = 0.0  # sim seconds stood at the end of a clearance
        self._stood_since: float | None = None
        self.waiting_for = ""  # what the latest clearance says the truck waits for
        self.desk_knows = False  # the latest clearance is of a leg the dispatcher's desk knows
        self._stood_for = ""  # what the open stand waits for (the latest name during it)
        self.status_since = 0.0
        self.status_s: dict[str, float] = {}  # sim time spent per status, closed intervals
        self.proc = self.env.process(self._run())

    # -- messages ---------------------------------------------------------------------
    def on_route(self, route: Route) -> None:
        """Take a Route sent to this truck: store it, wake the truck, or re-route it."""
        rid = route.route_id
        if route.truck_id is not None and route.truck_id != self.id:
            ignore_route(route, self.id, f"it is for truck {route.truck_id}")
            return
        if not route.waypoints:
            ignore_route(route, self.id, "it has no waypoints")
            return
        if route.task_id is None or route.leg is None:
            ignore_route(route, self.id, "it is not a task leg (no task_id or leg)")
            return
        if route.cancelled:
            self._cancelled(route)
            return
        known = self.latest.get(rid)
        if known is not None and route.revision <= known.revision:
            ignore_route(route, self.id, f"stale revision {route.revision} "
                                         f"(have {known.revision})")
            return
        if rid in self.driven:
            ignore_route(route, self.id, "that leg has been driven already")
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
            self.desk.routes_arrived(route.task_id, self.id)
            feed = self.desk.own_feed(route.task_id)
            if feed is not None:
                self.fleet.stations.learn(feed, legs)
            if self.wake is not None and not self.wake.triggered and self.fleet.to_wake(self):
                self.fleet.waiting -= 1

    def on_clearance(self, c: Clearance) -> None:
        """Take a Clearance: how far along its route (and revision) the truck may drive."""
        if not self.fleet.traffic:
            return
        key = (c.route_id, c.revision)
        grew = c.until_m > self.cleared.get(key, -1.0)
        if grew:
            self.cleared[key] = c.until_m
        if c.spans:
            self.spans = c.spans
        if c.deadlock:
            self.fleet.deadlocks.add(frozenset(c.deadlock))
        self.waiting_for = c.waiting_for or ""
        self.desk_knows = bool(c.spans)  # only a leg the desk knows has spans
        if c.waiting_for and self._stood_since is not None:
            self._stood_for = c.waiting_for
        if c.answers_seq is not None and c.answers_seq == self.answer_seq:
            self.answer_seq = None
            self.fleet.awaiting_clearance.discard(self.id)
        if grew and self.more is not None and not self.more.triggered:
            self.more.succeed()

    def _cancelled(self, route: Route) -> None:
        """The task of ``route`` was cancelled: forget it, or stop the cycle under way."""
        task_id = route.task_id
        if task_id == self.task_id:
            log.info("truck %s: task %s cancelled; stopping", self.id, task_id)
            self.proc.interrupt(route)
        elif task_id in self.legs:
            log.info("truck %s: task %s cancelled before it started", self.id, task_id)
            del self.legs[task_id]
            if task_id in self.ready:
                self.ready.remove(task_id)
        else:
            ignore_route(route, self.id, "a cancel of a task it is not on")

    # -- state ------------------------------------------------------------------------
    def where(self) -> tuple[Place, float, float, float | None]:
        """Position, speed, progress along the leg (0..1) and, with traffic, metres along the
        route's waypoints (else None), now."""
        if self.drive is None or self.route is None or self.leg is None:
            return self.pos, 0.0, 0.0, None
        pos, speed, dist = self._moving()
        length = self.leg.length_m
        return (pos, speed, min(1.0, dist / length) if length > 0 else 1.0,
                max(0.0, dist - self.offset_m) if self.fleet.traffic else None)

    def _moving(self) -> tuple[Place, float, float]:
        """Where on the leg the truck is now: position, speed, metres along the leg."""
        assert self.drive is not None
        pos, speed, dist = self.drive.sample(self.env.now - self.drive_t0)
        return pos, speed, self.drive_m + dist

    def _set_off(self, motion: LegTimes, from_m: float) -> None:
        """Drive ``motion`` (the leg, or a part of it starting ``from_m`` metres along) from now."""
        self.drive, self.drive_t0, self.drive_m = motion, self.env.now, from_m

    def state(self) -> TruckState:
        """The truck's TruckState now (position and progress interpolated while driving)."""
        pos, speed, progress, distance = self.where()
        self.seq += 1
        return TruckState(
            header=self.fleet.header(self.id, self.seq), truck_id=self.id, x=pos[0], y=pos[1],
            z=pos[2], speed_mps=speed, status=self.status, loaded=self.loaded,
            payload_t=self.spec.payload_t if self.loaded else 0.0, task_id=self.task_id,
            last_task=self.last_task,
            route_id=self.route.route_id if self.route else None,
            revision=self.route.revision if self.route else None, progress=progress,
            distance_m=distance)

    def on_road(self, distance: float | None) -> tuple[str, str, int]:
        """``(segment_id, lane, direction)`` at ``distance`` along the route, from the latest
        clearance's spans (see :data:`~fleet_sim.records.TRACE_COLUMNS`); empty: unknown."""
        if distance is None or self.route is None:
            return "", "", 0
        for sp in self.spans:  # a truck at a span's start (to rounding) is on the one before
            if sp.from_m + 1e-6 < distance <= sp.to_m + 1e-6 and sp.resource is not None:
                kind, _, rest = sp.resource.partition(":")
                if kind == "lane":
                    segment, _, lane = rest.rpartition(":")
                    return segment, lane, sp.direction
                if kind == "single":
                    return rest, "single", sp.direction
                return "", "junction", 0
        return "", "", 0

    def _report(self) -> None:
        """Publish the state as a request for a clearance (traffic): virtual time waits for
        the answer."""
        state = self.state()
        self.answer_seq = state.header.seq
        self.fleet.awaiting_clearance.add(self.id)
        self.fleet.link.publish_state(state)

    def set_status(self, status: TruckStatus) -> None:
        """Change status and publish the state; with traffic, a truck leaving a leg the
        dispatcher's desk knows waits (in virtual time) for the desk's answer, so what its
        leaving frees reaches the others at this sim time."""
        now = self.env.now
        self.status_s[self.status] = self.status_s.get(self.status, 0.0) + now - self.status_since
        leaving = self.status in _DRIVING and status not in _DRIVING and self.desk_knows
        self.status, self.status_since = status, now
        state = self.state()
        if leaving:
            self.desk_knows = False
            self.answer_seq = state.header.seq
            self.fleet.awaiting_clearance.add(self.id)
        self.fleet.link.publish_state(state)

    @property
    def awaiting_work(self) -> bool:
        """Idle and waiting for a task with both legs (parked trucks too)."""
        return self.wake is not None and not self.ready

    @property
    def has_next_task(self) -> bool:
        """Both legs of a task it has not started yet have come."""
        return bool(self.ready)

    def time_in_status(self, until: float) -> dict[str, float]:
        """Sim seconds spent in each status from 0 to ``until`` (the open interval closed)."""
        out = dict(self.status_s)
        out[self.status] = out.get(self.status, 0.0) + max(0.0, until - self.status_since)
        return out

    # -- behaviour --------------------------------------------------------------------
    def _run(self) -> Any:
        fleet, desk, env = self.fleet, self.desk, self.env
        while True:
            while not self.ready:
                self.wake = env.event()
                fleet.waiting += 1  # until on_route wakes it
                yield self.wake
            self.wake = None
            task_id = self.ready.pop(0)
            legs = self.legs.pop(task_id)
            feed = desk.own_feed(task_id)
            try:
                if feed is None:
                    yield from self._foreign(task_id, legs)
                    continue
                rec = yield from self._cycle(task_id, legs, feed)
            except simpy.Interrupt as intr:  # only a cancel gets here (_drive takes re-routes)
                assert isinstance(intr.cause, Route) and intr.cause.cancelled
                self._stop(task_id)
                if feed is None:
                    desk.foreign_done(self)
                else:
                    desk.truck_free(self)
                continue
            fleet.dumps.append(rec)
            desk.delivered(task_id, self.spec.payload_t)
            self.set_status("idle")
            yield desk.task_done(task_id)
            desk.truck_free(self)

    def _stop(self, task_id: str) -> None:
        """Stop where it is, off the task (a load stays on)."""
        if self.drive is not None:
            self.pos, _, _ = self._moving()
        self.route, self.leg, self.drive, self.task_id = None, None, None, None
        self.end_wait()
        self.fleet.cancelled.append((self.id, task_id, float(self.env.now)))
        self.set_status("idle")

    def _foreign(self, task_id: str, legs: dict[str, Route]) -> Any:
        """Drive a task this mine control did not issue; record it apart; no ``done`` awaited.

        The dispatcher sees the same states and TripReports as for an own task,
        so it marks the task done on the idle state published at the end.
        """
        log.info("truck %s: task %s is not one this mine control issued; driving it "
                 "(foreign task)", self.id, task_id)
        rec = yield from self._cycle(task_id, legs, None)
        self.fleet.foreign.append(rec)
        self.set_status("idle")
        self.desk.foreign_done(self)

    def _cycle(self, task_id: str, legs: dict[str, Route], feed: Feed | None) -> Any:
        """Drive to the origin, queue and load, haul, queue and dump; return the DumpRecord.

        The stations are the feed's for an own task (``feed``), else the nearest
        known ones to where each leg ends, chosen on arrival.
        """
        env = self.env
        self.task_id = task_id
        depart = env.now
        empty_s = yield from self._drive(legs["to_origin"].route_id, loaded=False)
        shovel = self._station(feed, "shovel")
        q_shovel, load_s = yield from self._serve(shovel, "loading")
        self.loaded = True
        haul_s = yield from self._drive(legs["haul"].route_id, loaded=True)
        dump = self._station(feed, "dump")
        q_dump, dump_s = yield from self._serve(dump, "dumping")
        self.loaded = False
        self.task_id, self.last_task = None, task_id
        names = ((feed.shovel, feed.destination) if feed is not None
                 else (shovel.spec.name, dump.spec.name))
        return DumpRecord(self.id, task_id, *names, self.spec.payload_t, env.now, q_shovel,
                          load_s, q_dump, dump_s, depart, empty_s, haul_s)

    def _drive_cleared(self, route: Route, lt: LegTimes, v_start: float) -> Any:
        """Drive leg ``lt`` of ``route`` within its clearances, setting off at ``v_start``:
        report at the start, every ``REPORT_M`` and where the clearance ends; plan each
        stretch to stop at the clearance's end (braking in time), and plan again from where
        it is, as fast as it goes, whenever the clearance grows; stand at the end until it
        does. A clearance too short to brake for is a hard stop (``Fleet.hard_stops``)."""
        env, fleet = self.env, self.fleet
        self.offset_m = max(0.0, lt.length_m - float(
            np.linalg.norm(np.diff(np.asarray(route.waypoints), axis=0), axis=1).sum()))
        key = (route.route_id, route.revision)
        self._set_off(lt.part(0.0, 0.0, 0.0), 0.0)  # stands until the first clearance
        stop_m, reported_m = 0.0, 0.0
        carried = v_start  # the speed it comes in with (a re-route): for the first plan only
        self._report()
        while True:
            _, v, d = self._moving()
            if d >= lt.length_m - 1e-9:
                return
            until = min(lt.length_m, self.cleared.get(key, 0.0) + self.offset_m)
            if until > stop_m + 1e-6:  # the clearance grew past the planned stop: plan again
                self.end_wait()
                v = max(v, carried)
                motion = lt.part(d, v, until)
                if motion.motion.v_in.size and motion.motion.v_in[0] < v - 1e-6:
                    fleet.hard_stops += 1
                self._set_off(motion, d)
                stop_m, carried = until, 0.0
            if d >= stop_m - 1e-9:  # at the end of its clearance: stand until it grows
                if self._stood_since is None:
                    self._stood_since, self._stood_for = float(env.now), self.waiting_for
                self.more = env.event()
                yield self.more
                self.more = None
                continue
            next_m = min(stop_m, reported_m + REPORT_M)
            if next_m <= d + 1e-9:
                next_m = stop_m
            assert self.drive is not None
            dt = self.drive.time_at(next_m - self.drive_m) - (env.now - self.drive_t0)
            self.more = env.event()
            yield env.timeout(max(0.0, dt)) | self.more
            grew, self.more = self.more.triggered, None
            if not grew or self._moving()[2] >= next_m - 1e-6:
                reported_m = next_m
                self._report()

    def end_wait(self, at: float | None = None) -> None:
        """A wait at the end of a clearance is over (it sets off, its task was cancelled, or
        the shift ends: ``at``, its end; else now)."""
        if self._stood_since is not None:
            now = float(self.env.now) if at is None else max(at, self._stood_since)
            self.waited_s += now - self._stood_since
            self.fleet.waits.append(WaitRecord(self.id, self._stood_for, self._stood_since, now))
            self._stood_since, self._stood_for = None, ""

    def _station(self, feed: Feed | None, kind: Kind) -> Station:
        stations = self.fleet.stations
        if feed is None:
            return stations.near(self.pos, kind, self.id, self.task_id)
        return stations.get(feed.shovel if kind == "shovel" else feed.destination, kind)

    def _serve(self, station: Station, status: TruckStatus) -> Any:
        """Queue at ``station`` (one truck at a time), be served; return (queue_s, service_s)."""
        env = self.env
        q0 = env.now
        self.set_status("queued")
        with station.resource.request() as req:
            yield req
            queued = env.now - q0
            service = station.spec.service_time_s(self.spec.payload_t, self.fleet.rng)
            self.set_status(status)
            self.fleet.services.append(ServiceRecord(station.spec.name, station.spec.kind,
                                                     self.id, env.now, env.now + service))
            yield env.timeout(service)
        return queued, service

    def _drive(self, route_id: str, *, loaded: bool) -> Any:
        """Drive the newest revision of ``route_id`` (re-routing on interrupts); return the
        travel time."""
        env, fleet = self.env, self.fleet
        route = self.latest[route_id]
        depart, first_eta, replans = env.now, route.eta_s, 0
        self.set_status("hauling" if loaded else "to_origin")
        length, v_start = 0.0, 0.0
        while True:
            # without traffic the leg starts at the speed the truck has (a re-route under
            # way); with traffic each stretch of it is planned from where the truck is
            lt = fleet.leg_times(route.waypoints, self.pos, self.spec.profile(loaded),
                                 route.speed_limits_mps, 0.0 if fleet.traffic else v_start)
            self.route, self.leg = route, lt
            if not fleet.traffic:
                self._set_off(lt, 0.0)
            try:
                if fleet.traffic:
                    yield from self._drive_cleared(route, lt, v_start)
                else:
                    yield env.timeout(lt.total_s)
                length += lt.length_m
                break
            except simpy.Interrupt as intr:
                assert isinstance(intr.cause, Route)  # only on_route interrupts a truck
                if intr.cause.cancelled:
                    raise  # the cycle stops (Truck._run), the truck where it is now
                self.pos, v_start, driven = self._moving()
                length += driven
                route = intr.cause
                replans += 1
                if not fleet.traffic:  # with traffic the new leg starts with a report
                    fleet.link.publish_state(self.state())
        end = route.waypoints[-1]
        self.pos = (float(end[0]), float(end[1]), float(end[2]))
        self.route, self.leg, self.drive = None, None, None
        self.driven.add(route_id)
        fleet.path_used(route.waypoints, loaded)
        trip = TripRecord(self.id, route.task_id or "", route.route_id, route.revision,
                          route.leg or "", loaded, depart, env.now, first_eta, env.now - depart,
                          length, replans, algorithm=route.algorithm, method=route.method,
                          plan_ms=route.plan_ms, cost=route.cost,
                          optimal_cost=route.optimal_cost, gap_pct=route.gap_pct,
                          search_cost=route.search_cost)
        fleet.trips.append(trip)
        self.seq += 1
        fleet.link.publish_trip(TripReport(
            header=fleet.header(self.id, self.seq), truck_id=self.id,
            route_id=route.route_id, revision=route.revision, task_id=route.task_id,
            leg=route.leg, loaded=loaded, planned_eta_s=first_eta,
            travel_time_s=trip.travel_time_s, length_m=length))
        return trip.travel_time_s
