"""The task book's part that works with the other dispatchers: who holds which truck
and task, and handing tasks over between them.

:mod:`dispatcher.service.ownership` decides who handles what (kept up to date in
:mod:`dispatcher.service.peers`: with a store, through the leases of
:mod:`dispatcher.service.leases`); this module carries the decisions out:

- a lease round (:meth:`Handover.on_leases`) lets go of the tasks of lost
  trucks, takes up the tasks claimed in the store (:meth:`Handover._adopt`,
  their routes reissued at the new epoch) and gives up the free trucks
  another member prefers;
- with a store every write for a task is fenced
  (:class:`~dispatcher.store.Fence`): a task another dispatcher has claimed,
  or a truck whose lease this one has lost, raises
  :class:`~dispatcher.store.Fenced` before anything is published, and
  :meth:`Handover.on_fenced` lets the task go;
- a failed store write (:meth:`Handover.on_store_error`) lets its task go
  from memory; it is taken up again from the store once the store answers;
- a named task waits for its truck's lease (:meth:`Handover._start_waiting`);
- the other dispatchers' statuses and tokens say which trucks they keep busy
  (``foreign_task``) and, without leases, share the trucks out again.

:class:`Handover` is a mixin of :class:`~dispatcher.service.tasks.TaskBook`,
not an object of its own: it reads and changes the same tasks, trucks, queue
and waiting named tasks as the book's other parts, and calls into them (a
claimed task is assigned, a let-go one releases its truck) as they call into
it (a truck report starts a waiting task). One object keeps that state in one
place on the control thread; the attributes and methods it needs from the
other parts are declared below, so mypy checks them against the book's.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from pydantic import ValidationError

from dispatcher.errors import to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.protocol import Error, Keys, Route, TaskStatus, TruckState, decode
from dispatcher.protocol.route_body import planned_part, route_json
from dispatcher.service.leases import LeaseKeeper, LeaseView
from dispatcher.service.peers import Peers
from dispatcher.service.planning import Headers
from dispatcher.service.records import LIVE, Leg, TaskRecord, TruckRecord, resumed_task
from dispatcher.site import Site
from dispatcher.store import Fence, Fenced, StoredTask, StoreError, TaskStore

__all__ = ["Handover"]

log = logging.getLogger(__name__)

_FOREIGN_KEPT = 100_000
"""Other dispatchers' tasks remembered at most (bounded: they come off the bus). A repeat
of one forgotten here is handled by whoever owns its id now (a shared store will tell)."""


class Handover:
    """Ownership across dispatchers: leases, claimed tasks, fencing, store failures, and
    what the other dispatchers say of their tasks."""

    # the book's state (set in TaskBook.__init__)
    me: str
    keys: Keys
    site: Site
    metrics: DispatcherMetrics
    headers: Headers
    store: TaskStore | None
    leases: LeaseKeeper | None
    peers: Peers
    _tasks: dict[str, TaskRecord]
    _trucks: dict[str, TruckRecord]
    _pending: list[str]
    _waiting: dict[str, str]  # truck -> a named task waiting for it (see _start_waiting)
    _foreign_tasks: dict[str, str]  # task id -> the other dispatcher holding it
    _take_up_later: set[str]  # let go on a store failure (on_store_error)

    if TYPE_CHECKING:  # the book's other parts (tasks, reports, outcomes)
        def dispatch_pending(self) -> None: ...
        def _assign(self, rec: TaskRecord, truck: TruckRecord) -> None: ...
        def _fail(self, rec: TaskRecord, error: Error) -> None: ...
        def _send_again(self, truck: TruckRecord) -> None: ...
        def _release_truck(self, rec: TaskRecord) -> None: ...
        def _publish_status(self, rec: TaskRecord) -> None: ...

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
            if rec.status in ("accepted", *LIVE) and (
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
        if rec.status in LIVE and truck is not None and rec.legs \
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
