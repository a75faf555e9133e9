"""The task book's operator part: cancelling a task, and listing tasks and trucks.

What an operator's console asks of a dispatcher (:mod:`dispatcher.protocol.operator`),
answered on the control thread from the book's own records:

- :meth:`Console.cancel` ends a task ``failed`` with the code ``cancelled``,
  wherever it stands short of finished: queued for a truck, waiting for its
  truck's lease, being planned, or under way. Its truck is free at once; a
  truck that had its routes gets a last revision of the leg it was on (or
  would start) marked ``cancelled`` on its route key, so it stops and drops
  the task. A finished task is not changed (``conflict``);
- :meth:`Console.task_list` and :meth:`Console.truck_list`: what this
  dispatcher holds. With several dispatchers each answers for its own; a
  client merges the replies.

A mixin of :class:`~dispatcher.service.tasks.TaskBook`, like the book's other
parts (see there); what it needs of them is declared below for mypy.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from dispatcher.errors import Conflict, to_error
from dispatcher.protocol import (
    Error,
    ErrorCode,
    Keys,
    Route,
    TaskList,
    TaskQuery,
    TaskStatus,
    TruckInfo,
    TruckList,
    encode,
)
from dispatcher.protocol.operator import MAX_LISTED
from dispatcher.service.leases import LeaseKeeper
from dispatcher.service.peers import Peers
from dispatcher.service.planning import Headers
from dispatcher.service.records import LIVE, Leg, TaskRecord, TruckRecord
from dispatcher.service.terrain import TerrainVersions
from dispatcher.transport import Bus

__all__ = ["Console"]

log = logging.getLogger(__name__)


class Console:
    """Cancel a task; list the tasks and trucks this dispatcher holds."""

    # the book's state (set in TaskBook.__init__)
    me: str
    bus: Bus
    keys: Keys
    headers: Headers
    leases: LeaseKeeper | None
    terrains: TerrainVersions
    peers: Peers
    _tasks: dict[str, TaskRecord]
    _trucks: dict[str, TruckRecord]
    _pending: list[str]
    _waiting: dict[str, str]

    if TYPE_CHECKING:  # the book's other parts
        def dispatch_pending(self) -> None: ...
        def answers_unknown(self, key_id: str) -> bool: ...
        def status_of(self, task_id: str) -> TaskStatus | None: ...
        def _fail(self, rec: TaskRecord, error: Error) -> None: ...
        def _owns_truck(self, truck_id: str) -> bool: ...

    # -- cancel ---------------------------------------------------------------------------
    def cancel(self, task_id: str, reason: str | None) -> TaskStatus | Error | None:
        """Cancel ``task_id``: its final status, an Error, or None (not this one's to answer).

        Errors: ``conflict`` for a finished task (done, or failed before),
        ``unknown_task`` from the one dispatcher that would handle an unknown id.
        """
        rec = self._tasks.get(task_id)
        if rec is None:
            stored = self.status_of(task_id)  # a store remembers tasks that left memory
            if stored is not None and stored.status in ("done", "failed"):
                return _finished(task_id, stored.status)
            if stored is None and self.answers_unknown(task_id):
                return Error(code=ErrorCode.UNKNOWN_TASK, message=f"no task {task_id!r}",
                             field="task_id")
            return None  # another dispatcher holds it (or will say it is unknown)
        if rec.status in ("done", "failed"):
            return _finished(task_id, rec.status)
        if task_id in self._pending:
            self._pending.remove(task_id)
        for truck_id in [t for t, waiting in self._waiting.items() if waiting == task_id]:
            del self._waiting[truck_id]
            if self._trucks[truck_id].task_id == task_id:
                self._trucks[truck_id].task_id = None
        truck = self._trucks.get(rec.truck_id) if rec.truck_id is not None else None
        stop = self._stop_route(rec, truck) if rec.status in LIVE else None
        why = f"cancelled by an operator: {reason}" if reason else "cancelled by an operator"
        self._fail(rec, Error(code=ErrorCode.CANCELLED, message=why, field="task_id"))
        if stop is not None and truck is not None:
            self.bus.put(self.keys.truck_route(truck.truck_id), stop)
        log.info("task %s cancelled (%s)", task_id, reason or "no reason given")
        self.dispatch_pending()  # its truck is free
        assert rec.last_status is not None
        return rec.last_status

    def _stop_route(self, rec: TaskRecord, truck: TruckRecord | None) -> bytes | None:
        """The ``cancelled`` revision of the leg ``truck`` is on (or would start next)."""
        leg = _current_leg(rec, truck)
        if leg is None or truck is None:
            return None
        state = truck.state
        if state is not None:
            point = (state.x, state.y, state.z)
        else:
            point = self.terrains.current.world(*(leg.start or leg.goal))
        leg.revision += 1
        route = Route(header=self.headers.next(), route_id=leg.route_id, revision=leg.revision,
                      task_id=leg.task_id, truck_id=leg.truck_id, leg=leg.leg,  # type: ignore[arg-type]
                      epoch=rec.epoch if self.leases is not None else None,
                      terrain_version=leg.terrain_version, algorithm="none",
                      profile=leg.profile.name, optimal=False, waypoints=(point,), length_m=0.0,
                      cost=0.0, eta_s=0.0, max_grade_pct=0.0, nodes_expanded=0, plan_ms=0.0,
                      cancelled=True)
        leg.message = encode(route)
        return leg.message

    # -- lists ----------------------------------------------------------------------------
    def task_list(self, query: TaskQuery) -> TaskList:
        """This dispatcher's tasks in memory, newest first, filtered by ``query``."""
        wanted = set(query.status)
        out: list[TaskStatus] = []
        truncated = False
        for rec in reversed(list(self._tasks.values())):
            status = rec.last_status
            if status is None or (wanted and status.status not in wanted):
                continue
            if len(out) >= query.limit:
                truncated = True
                break
            out.append(status)
        return TaskList(header=self.headers.next(), dispatcher_id=self.me, tasks=tuple(out),
                        truncated=truncated)

    def truck_list(self) -> TruckList:
        """Every truck of the site as this dispatcher sees it, by id."""
        infos = []
        for truck_id in sorted(self._trucks)[:MAX_LISTED]:
            truck = self._trucks[truck_id]
            rec = self._tasks.get(truck.task_id) if truck.task_id else None
            if rec is not None and rec.truck_id != truck_id:
                rec = None  # a reservation while candidates are planned, not its task
            s = truck.state
            infos.append(TruckInfo(
                truck_id=truck_id, alive=truck.alive, status=s.status if s else None,
                task_id=rec.task.task_id if rec else (truck.foreign_task or None),
                task_status=rec.status if rec else None,
                x=s.x if s else None, y=s.y if s else None, z=s.z if s else None,
                speed_mps=s.speed_mps if s else None, loaded=bool(s and s.loaded),
                payload_t=s.payload_t if s else 0.0, route_id=s.route_id if s else None,
                revision=s.revision if s else None, progress=s.progress if s else 0.0,
                eta_s=_eta_left(rec, truck) if rec else None,
                held=self._owns_truck(truck_id)))
        return TruckList(header=self.headers.next(), dispatcher_id=self.me, trucks=tuple(infos))


def _finished(task_id: str, status: str) -> Error:
    return to_error(Conflict(f"task {task_id!r} is already {status}; it stands as it ended",
                             field="task_id"))


def _current_leg(rec: TaskRecord, truck: TruckRecord | None) -> Leg | None:
    """The published leg ``truck`` is driving, else the first not driven yet, else (every leg
    driven, the truck queued or dumping at the end) the last one."""
    published = [leg for leg in rec.legs if leg.revision and not leg.done]
    if truck is not None and truck.state is not None:
        on = next((leg for leg in published if leg.route_id == truck.state.route_id), None)
        if on is not None:
            return on
    if published:
        return published[0]
    return rec.legs[-1] if rec.legs and rec.legs[-1].revision else None


def _eta_left(rec: TaskRecord, truck: TruckRecord) -> float | None:
    """Seconds left on ``rec``: the legs not driven, the one being driven by its progress.

    An estimate: station queues and service times are not counted, and the
    truck's progress is its share of the leg's length, not of its time.
    """
    if not rec.legs or not all(leg.revision for leg in rec.legs):
        return rec.eta_s
    state = truck.state
    left = 0.0
    for leg in rec.legs:
        if leg.done:
            continue
        share = state.progress if state is not None and state.route_id == leg.route_id else 0.0
        left += leg.eta_s * (1.0 - share)
    return left
