"""The task book's part that hears from the trucks: their states, trips and tokens, and
the deadlines those are held to.

A truck's state moves its task on (``assigned`` -> ``in_progress``; ``done`` on
its first idle, empty report once it has its load: see :func:`_past_the_load`),
a TripReport marks a leg driven, a truck's token coming back sends its task's
status and routes again, and once a second (:meth:`TruckReports.on_tick`) the
pure rules of :mod:`dispatcher.service.deadlines` decide whether a task's leg is
planned again from its truck or the task is taken off it. This module carries
those verdicts out.

:class:`TruckReports` is a mixin of :class:`~dispatcher.service.tasks.TaskBook`,
not an object of its own: a report changes the same task and truck records the
book's other parts do, and calls into them (a leg planned again, a task
finished or failed, a waiting named task started); one object keeps that state
in one place on the control thread. The attributes and methods it needs from
the other parts are declared below, so mypy checks them against the book's.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from dispatcher.metrics import DispatcherMetrics
from dispatcher.protocol import Error, ErrorCode, TripReport, TruckState, decode
from dispatcher.service import deadlines
from dispatcher.service.records import LIVE, Leg, TaskRecord, TruckRecord
from dispatcher.service.terrain import TerrainVersions
from dispatcher.service.traffic import TrafficDesk
from dispatcher.store import Fence, TaskStore
from planner import Cell

__all__ = ["TruckReports"]

log = logging.getLogger(__name__)


class TruckReports:
    """What trucks report (state, trips, liveliness) and the deadlines of their tasks."""

    # the book's state (set in TaskBook.__init__)
    terrains: TerrainVersions
    metrics: DispatcherMetrics
    store: TaskStore | None
    truck_silence_s: float
    progress_s: float
    _tasks: dict[str, TaskRecord]
    _trucks: dict[str, TruckRecord]
    _pending: list[str]
    _waiting: dict[str, str]
    _take_up_later: set[str]
    traffic: TrafficDesk | None

    if TYPE_CHECKING:  # the book's other parts (tasks, handover, outcomes)
        def dispatch_pending(self) -> None: ...
        def _plan_leg(self, leg: Leg, start: Cell) -> None: ...
        def _truck_cell(self, truck: TruckRecord) -> Cell: ...
        def _start_waiting(self, truck: TruckRecord) -> None: ...
        def _note_foreign_state(self, truck: TruckRecord, state: TruckState) -> bool: ...
        def _take_up_again(self) -> None: ...
        @contextmanager
        def _writing(self, task_id: str) -> Iterator[None]: ...
        def _fence(self, rec: TaskRecord) -> Fence | None: ...
        def _finish(self, rec: TaskRecord) -> None: ...
        def _fail(self, rec: TaskRecord, error: Error) -> None: ...
        def _release_truck(self, rec: TaskRecord) -> None: ...
        def _publish_status(self, rec: TaskRecord) -> None: ...
        def _publish_route(self, leg: Leg) -> None: ...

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
        if self.traffic is not None:
            self.traffic.on_state(state, self._leg_message(truck, state))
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

    def _leg_message(self, truck: TruckRecord, state: TruckState) -> bytes | None:
        """The encoded route of this dispatcher's leg the state names (None: none)."""
        rec = self._tasks.get(truck.task_id) if truck.task_id else None
        if rec is None or rec.truck_id != truck.truck_id or state.route_id is None:
            return None
        return next((leg.message for leg in rec.legs
                     if leg.route_id == state.route_id and leg.message), None)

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
            if rec is None or rec.status not in LIVE:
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


def _past_the_load(rec: TaskRecord) -> bool:
    """Whether the task's truck has its load (or has dumped it): its haul was reported
    driven, it was seen loaded, or its way to the origin was driven (what follows is
    loading, never idle). Then the truck's own report that it is idle, empty and free
    means the load is dumped, even when the haul's TripReport was lost (a cut, a
    restart of this dispatcher: the legs' trips are stored)."""
    return rec.hauled or rec.loaded_seen or any(
        leg.leg == "to_origin" and leg.done for leg in rec.legs)
