"""The simulation: trucks, shovels, dumps and mine control on one simpy clock; the drivers.

One model, two clocks: :class:`Simulation` runs on a ``simpy.Environment``
(virtual time, as fast as possible) or a ``simpy.rt.RealtimeEnvironment``
(``factor = 1 / speedup``, ``strict=False``) for a live demo. The parts, each
in its module: the trucks and what they share (:mod:`fleet_sim.truck`), the
shovels and dumps (:mod:`fleet_sim.stations`), and mine control, which issues
the tasks and follows the dispatcher's answers (:mod:`fleet_sim.control`).
This module builds them, hands them the dispatcher's messages and runs the
clock.

Messages from the dispatcher arrive on a transport thread and are handed in
through a thread-safe queue; only the driver thread (the one in
:meth:`Simulation.run`) touches the model. In virtual time, while a request to
the dispatcher is outstanding (a task whose routes have not come, a finished
task whose ``done`` status has not come, a truck held for foreign routes) the
clock does not advance: the driver blocks on the queue (at most
``reply_timeout_s`` of wall time per wait, else :class:`DispatcherTimeout`; a
``stop`` event ends the wait), so results do not depend on wall speed.

Every random draw comes from one seeded ``numpy.random.Generator``, drawn in
event order: the same seed and the same dispatcher answers give the same
report, number for number. A run in which the dispatcher hands a sim truck a
task this mine control did not issue (a *foreign* task) is the exception: when
that happens depends on wall time (see :mod:`fleet_sim.control`).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np
import simpy
import simpy.rt

from fleet_sim.config import ShiftPlan, TruckSpec
from fleet_sim.control import MineControl
from fleet_sim.link import ClearanceIn, DispatchLink, Incoming, RouteIn, StatusIn
from fleet_sim.records import SimResult
from fleet_sim.stations import Stations
from fleet_sim.truck import Fleet, Truck, ignore_route

__all__ = ["DispatcherTimeout", "Simulation"]

STOP_POLL_S = 0.2
"""Wall seconds between the driver's looks at the ``stop`` event and at unanswered tasks
while it waits (the real-time clock, an answer from the dispatcher)."""

EPOCH = datetime(2026, 1, 1, tzinfo=UTC)
"""Default wall-clock stamp of sim time 0 (headers carry ``start_time + now``)."""


class DispatcherTimeout(RuntimeError):
    """The dispatcher did not answer an outstanding request within ``reply_timeout_s``."""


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
    traffic
        Trucks drive only as far as their clearances (the site's ``[traffic]``; see
        :meth:`fleet_sim.truck.Truck.on_clearance`): each state a driving truck
        reports is a request the dispatcher answers with its clearance, and virtual
        time waits for that answer.
    trace_period_s
        Sample every truck's position this often (sim seconds) into the result's
        ``trace`` (``trace.csv``); None: no trace.

    Notes
    -----
    The parts are attributes: ``fleet`` (:class:`~fleet_sim.truck.Fleet`: the
    trucks and their records), ``control``
    (:class:`~fleet_sim.control.MineControl`: the tasks issued) and
    ``stations``. The order they are made in is the order of the first simpy
    events (every truck's process, in fleet order, then mine control's start,
    then the periodic states), and so part of what makes a run repeat.
    """

    def __init__(self, trucks: Sequence[TruckSpec], plan: ShiftPlan, link: DispatchLink, *,
                 seed: int | None = None, speedup: float | None = None, run_id: str = "sim",
                 reply_timeout_s: float = 15.0, start_time: datetime = EPOCH,
                 traffic: bool = False, trace_period_s: float | None = None) -> None:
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
        self.stations = Stations(self.env, plan)
        self.fleet = Fleet(self.env, self.rng, link, self.stations, start_time, traffic=traffic)
        self.control = MineControl(self.env, plan, link, self.fleet.trucks, run_id=run_id,
                                   virtual=speedup is None, reply_timeout_s=reply_timeout_s)
        for spec in trucks:
            self.fleet.add(spec, self.control)
        self.env.process(self._start())
        if self.link.periodic_states:
            self.env.process(self.fleet.report_states(plan.state_period_s))
        if trace_period_s is not None:
            if not trace_period_s > 0:
                raise ValueError(f"trace_period_s must be > 0, got {trace_period_s!r}")
            self.env.process(self.fleet.sample_trace(trace_period_s))

    @property
    def trucks(self) -> dict[str, Truck]:
        """The trucks by id, in fleet order."""
        return self.fleet.trucks

    @property
    def outstanding(self) -> int:
        """Requests to the dispatcher not yet answered (virtual time waits for them): see
        :meth:`fleet_sim.control.MineControl.outstanding`."""
        return self.control.outstanding(self.fleet.waiting) + len(self.fleet.awaiting_clearance)

    def _start(self) -> Any:
        """At t=0: every truck's state, then one task per truck, in fleet order."""
        self.fleet.publish_states()
        for truck in self.fleet.trucks.values():
            self.control.truck_free(truck)
        yield self.env.timeout(0)

    def handle(self, msg: Incoming) -> None:
        """Apply one dispatcher message to the model (driver thread only)."""
        if isinstance(msg, RouteIn):
            self.control.heard(msg.route.task_id)
            truck = self.fleet.trucks.get(msg.truck_id)
            if truck is None:
                ignore_route(msg.route, msg.truck_id, "no such truck in this simulation")
            else:
                truck.on_route(msg.route)
        elif isinstance(msg, StatusIn):
            self.control.heard(msg.status.task_id)
            self.control.on_status(msg.status)
        elif isinstance(msg, ClearanceIn):
            truck = self.fleet.trucks.get(msg.clearance.truck_id)
            if truck is not None:
                truck.on_clearance(msg.clearance)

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
        self.link.start(list(self.fleet.trucks), self.inbox.put)
        try:
            if self.speedup is None:
                end = self._run_virtual(duration_s, progress, stop)
            else:
                end = self._run_realtime(duration_s, progress, stop)
        finally:
            self.link.close()
        fleet = self.fleet
        for truck in fleet.trucks.values():
            truck.end_wait(end)  # a stand open at the end counts up to the end
        return SimResult(
            duration_s=end, seed=self.seed, truck_ids=tuple(fleet.trucks),
            trips=tuple(fleet.trips), dumps=tuple(fleet.dumps),
            failed_tasks=self.control.failed_tasks, foreign=tuple(fleet.foreign),
            cancelled=tuple(fleet.cancelled),
            services=tuple(fleet.services),
            status_s={t.id: t.time_in_status(end) for t in fleet.trucks.values()},
            shovels=tuple(dict.fromkeys(f.shovel for f in self.plan.feeds)),
            paths=fleet.paths(), traffic=fleet.traffic,
            clearance_wait_s={t.id: t.waited_s for t in fleet.trucks.values()},
            trace=tuple(fleet.trace), deadlocks=len(fleet.deadlocks), waits=tuple(fleet.waits),
            hard_stops=fleet.hard_stops)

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
            self.fleet.wake_due()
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
                self.control.resend_unanswered()
                self.control.end_holds()
                if (stop is not None and stop.is_set()) or not self.outstanding:
                    return None
                if time.monotonic() >= deadline:
                    raise DispatcherTimeout(
                        f"no answer from the dispatcher within {self.reply_timeout_s:g} s: "
                        f"{self.control.unanswered()} (sim t={self.env.now:.1f} s)"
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
            self.control.resend_unanswered()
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
            self.fleet.wake_due()
        return until
