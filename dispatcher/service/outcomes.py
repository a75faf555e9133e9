"""The task book's part that ends tasks and speaks on the bus: ``done``, ``failed``,
refusals, and every task status and route the dispatcher publishes.

A task ends ``done`` (its load dumped) or ``failed`` with an
:class:`~dispatcher.protocol.Error`; either frees its truck, and the newest
``finished_kept`` finished tasks stay in memory (:meth:`Outcomes._retire`). A
task message that is not taken is refused with a failed status on its status
key; a repeat with other content on its ``refused`` key. With a store, a status
is written (fenced) before it is published, so what a client has seen survives
a restart; :meth:`Outcomes.status_of` reads either.

:class:`Outcomes` is a mixin of :class:`~dispatcher.service.tasks.TaskBook`,
not an object of its own: every other part of the book ends its tasks and
publishes through it, on the same records, on the control thread. The
attributes and methods it needs from the other parts are declared below, so
mypy checks them against the book's.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from dispatcher.errors import Conflict, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.protocol import Error, Keys, TaskStatus, encode
from dispatcher.service.leases import LeaseKeeper
from dispatcher.service.planning import Headers
from dispatcher.service.records import Leg, TaskRecord, TruckRecord
from dispatcher.store import Fence, StoredTask, TaskStore
from dispatcher.transport import Bus

__all__ = ["Outcomes"]

log = logging.getLogger(__name__)


class Outcomes:
    """How tasks end (done, failed, retired), refusals, and publishing statuses and routes."""

    # the book's state (set in TaskBook.__init__)
    bus: Bus
    keys: Keys
    metrics: DispatcherMetrics
    headers: Headers
    store: TaskStore | None
    leases: LeaseKeeper | None
    finished_kept: int
    _finished: deque[str]  # done or failed, oldest first (see _retire)
    _tasks: dict[str, TaskRecord]
    _trucks: dict[str, TruckRecord]

    if TYPE_CHECKING:  # the book's other parts (tasks, handover, reports)
        def dispatch_pending(self) -> None: ...
        def release_versions(self) -> None: ...
        def _send_again(self, truck: TruckRecord) -> None: ...
        @contextmanager
        def _writing(self, task_id: str) -> Iterator[None]: ...
        def _fence(self, rec: TaskRecord) -> Fence | None: ...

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
