"""Mine control: the HaulTasks the simulation issues, and what it does with the answers.

:class:`MineControl` issues one task per truck as it comes free, for the open
feed with the fewest trucks on it (:func:`pick_feed`, a pure function of the
plan and the tallies): named for the truck (``mode="named"``) or for whoever
the dispatcher picks (``mode="dispatcher"``). It then follows each task's
answers: the routes (a truck tells it, :meth:`MineControl.routes_arrived`), the
``done`` a truck waits for before its next task (:meth:`MineControl.task_done`),
and a ``failed``, retried after ``retry_s``. A task not heard of for
:data:`RESEND_S` of wall time is sent again (:meth:`MineControl.resend_unanswered`).

It is the :class:`~fleet_sim.truck.TaskDesk` of the trucks, and tells the
driver how many requests are unanswered (:meth:`MineControl.outstanding`): in
virtual time the clock does not move while any is.

Foreign tasks (one this mine control did not issue, given to a sim truck):
:meth:`MineControl.foreign_done` keeps the own tasks in flight at one per
truck afterwards, and in named mode a ``conflict`` refusal for a truck idle
here holds the virtual clock up to :data:`FOREIGN_HOLD_S` for the foreign
routes (:meth:`MineControl.end_holds` lets it go). See docs/FLEET_SIM.md,
*Foreign tasks*.

Notes
-----
Only the driver thread calls in. The resends and holds go by wall time
(``time.monotonic``), so they change when things happen on the wire, never the
sim's numbers: a repeated task id is idempotent at the dispatcher. A run with
a foreign task is not reproducible (when the dispatcher hands it over depends
on wall time).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import simpy

from dispatcher.protocol import ErrorCode, HaulTask, Point, TaskStatus
from fleet_sim.config import Feed, ShiftPlan
from fleet_sim.link import DispatchLink
from fleet_sim.truck import Truck

__all__ = ["FOREIGN_HOLD_S", "RESEND_S", "MineControl", "pick_feed"]

log = logging.getLogger(__name__)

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


@dataclass
class _TaskInfo:
    task: HaulTask
    feed: Feed


def pick_feed(feeds: Sequence[Feed], delivered: Mapping[Feed, float],
              inflight: Mapping[Feed, int]) -> Feed | None:
    """The open feed with the fewest trucks on it (ties: plan order); None if none is open.

    A feed is open while it has no target or has delivered less than it
    (tonnes of loads dumped; loads under way do not count).

    >>> a, b = Feed("s1", "d"), Feed("s2", "d", target_t=100.0)
    >>> pick_feed([a, b], {a: 0.0, b: 0.0}, {a: 1, b: 0}) == b
    True
    >>> pick_feed([a, b], {a: 0.0, b: 100.0}, {a: 1, b: 0}) == a
    True
    """
    open_ = [f for f in feeds if f.target_t is None or delivered[f] < f.target_t]
    return min(open_, key=lambda f: inflight[f]) if open_ else None


class MineControl:
    """The shift's task issuer and its bookkeeping of the dispatcher's answers.

    Parameters
    ----------
    env
        The simulation's clock.
    plan
        Feeds, task mode, ``retry_s``.
    link
        Where tasks are sent.
    trucks
        The fleet by id, in fleet order (read only; it may be filled after this is made).
    run_id
        Prefix of the task ids (``f"{run_id}-{n:05d}"``).
    virtual
        Virtual time: refusals of a truck idle here hold the clock for foreign routes.
    reply_timeout_s
        The driver's wall budget per answer; a hold lasts at most half of it.
    """

    def __init__(self, env: simpy.Environment, plan: ShiftPlan, link: DispatchLink,
                 trucks: Mapping[str, Truck], *, run_id: str, virtual: bool,
                 reply_timeout_s: float) -> None:
        self.env = env
        self.plan = plan
        self.link = link
        self.trucks = trucks
        self.run_id = run_id
        self.virtual = virtual
        self.reply_timeout_s = reply_timeout_s
        self.tasks: dict[str, _TaskInfo] = {}  # every own task issued, by id
        self.failed_tasks = 0
        self._retries: dict[str, int] = {}  # truck -> retries of failed own tasks scheduled
        self._holds: dict[str, float] = {}  # truck -> wall deadline for foreign routes to it
        self._held_in_vain: set[str] = set()  # trucks whose last hold ended without routes
        self._awaiting_routes: set[str] = set()
        self._heard: dict[str, float] = {}  # outstanding task -> wall time it was last heard of
        self._done_events: dict[str, simpy.Event] = {}
        self._done: set[str] = set()
        self._ended: set[str] = set()  # failed after their routes came (_ended_under_way)
        self._counter = 0
        self._delivered = {f: 0.0 for f in plan.feeds}
        self._inflight = {f: 0 for f in plan.feeds}

    # -- issuing ----------------------------------------------------------------------
    def truck_free(self, truck: Truck) -> None:
        """Issue the next HaulTask for ``truck`` (named mode) or for whoever is free."""
        feed = pick_feed(self.plan.feeds, self._delivered, self._inflight)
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
        self.tasks[task_id] = _TaskInfo(task, feed)
        self._inflight[feed] += 1
        self._awaiting_routes.add(task_id)
        log.info("task %s: %s -> %s for %s at t=%.1f s", task_id, feed.shovel, feed.destination,
                 truck.id if named else "any truck", self.env.now)
        self._heard[task_id] = time.monotonic()
        self.link.send_task(task)

    def _retry(self, truck: Truck) -> Any:
        """Issue a failed task's successor after ``retry_s``; in named mode, not for a truck
        busy meanwhile (with a foreign task: :meth:`foreign_done` issues its next)."""
        yield self.env.timeout(self.plan.retry_s)
        self._retries[truck.id] -= 1
        if self.plan.mode == "named" and not truck.awaiting_work:
            log.info("truck %s: busy with a task this mine control did not issue; its next "
                     "task is issued when it is free", truck.id)
            return
        self.truck_free(truck)

    # -- what the trucks tell it (TaskDesk) -------------------------------------------
    def own_feed(self, task_id: str) -> Feed | None:
        """The feed of own task ``task_id``; None for a task this mine control did not issue."""
        info = self.tasks.get(task_id)
        return info.feed if info is not None else None

    def routes_arrived(self, task_id: str, truck_id: str) -> None:
        """Both legs of ``task_id`` have come to ``truck_id``: the task is answered, and any
        hold for that truck is over."""
        self._holds.pop(truck_id, None)
        self._held_in_vain.discard(truck_id)
        self._awaiting_routes.discard(task_id)

    def delivered(self, task_id: str, tonnes: float) -> None:
        """Own task ``task_id``'s load is dumped: count it to its feed."""
        feed = self.tasks[task_id].feed
        self._delivered[feed] += tonnes
        if task_id not in self._ended:  # (an ended one left the tally already)
            self._inflight[feed] -= 1

    def task_done(self, task_id: str) -> simpy.Event:
        """An event that fires once the dispatcher has said the task is ``done``."""
        ev = self.env.event()
        if task_id in self._done:
            ev.succeed()
        else:
            self._done_events[task_id] = ev
        return ev

    def foreign_done(self, truck: Truck) -> None:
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
        if truck.has_next_task:  # its next task came while it drove this one; decide after it
            return
        takers = 1 if self.plan.mode == "named" else 1 + sum(
            t.awaiting_work for t in self.trucks.values() if t is not truck)
        waiting = self._own_tasks_waiting(truck)
        if waiting < takers:
            self.truck_free(truck)
        else:
            log.info("truck %s: free after a foreign task; %d own task(s) already wait for "
                     "%d truck(s)", truck.id, waiting, takers)

    def _own_tasks_waiting(self, truck: Truck) -> int:
        """Own tasks issued and not yet routed (or failed, a retry scheduled) that ``truck``
        could take: named for it (named mode), or any (dispatcher mode)."""
        if self.plan.mode == "named":
            return (sum(self.tasks[t].task.truck_id == truck.id for t in self._awaiting_routes)
                    + self._retries.get(truck.id, 0))
        return len(self._awaiting_routes) + sum(self._retries.values())

    # -- what the dispatcher tells it -------------------------------------------------
    def heard(self, task_id: str | None) -> None:
        """A message about ``task_id`` came: its resend clock starts again (if outstanding)."""
        if task_id in self._heard:
            self._heard[task_id] = time.monotonic()

    def on_status(self, status: TaskStatus) -> None:
        """Apply a TaskStatus: ``done`` releases the truck waiting on it; ``failed`` before
        the routes came schedules a retry (and, a ``conflict`` in named mode, a hold)."""
        info = self.tasks.get(status.task_id)
        if info is None:
            return  # another client's task
        if status.status == "done":
            self._done.add(status.task_id)
            self._heard.pop(status.task_id, None)
            ev = self._done_events.pop(status.task_id, None)
            if ev is not None:
                ev.succeed()
        elif status.status == "failed" and status.task_id not in self._awaiting_routes \
                and status.task_id not in self._done:
            self._ended_under_way(status)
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

    def _ended_under_way(self, status: TaskStatus) -> None:
        """A task whose routes came failed (an operator cancelled it, or the dispatcher took
        it off its truck): it delivers nothing; a truck waiting for its ``done`` goes on.
        The truck itself stops on the cancelled route (:meth:`Truck.on_route`) and asks
        for its next task."""
        info = self.tasks[status.task_id]
        self._done.add(status.task_id)  # ended: counted once, whatever comes after
        self._ended.add(status.task_id)
        self._heard.pop(status.task_id, None)
        self._inflight[info.feed] -= 1
        self.failed_tasks += 1
        err = status.error
        log.warning("task %s ended under way: %s %s", status.task_id,
                    err.code.value if err else "?", err.message if err else "")
        ev = self._done_events.pop(status.task_id, None)
        if ev is not None:
            ev.succeed()

    def _hold_for_foreign(self, truck: Truck) -> None:
        """The dispatcher refused an own task for ``truck`` as busy (named mode) while the sim
        has it idle: it is handing the truck a task this mine control did not issue. In
        virtual time, hold the clock for its routes, at most :data:`FOREIGN_HOLD_S` of wall
        time, and not again for this truck until it has had routes (a truck held by an
        earlier run's task would cost that much on every retry)."""
        if not self.virtual or not truck.awaiting_work or truck.id in self._held_in_vain:
            return
        log.info("truck %s: busy in the dispatcher, idle here: waiting up to %g s for a task "
                 "this mine control did not issue", truck.id, FOREIGN_HOLD_S)
        self._holds[truck.id] = time.monotonic() + min(FOREIGN_HOLD_S, self.reply_timeout_s / 2)

    # -- for the driver ---------------------------------------------------------------
    def outstanding(self, trucks_waiting: int) -> int:
        """Requests to the dispatcher not yet answered, with ``trucks_waiting`` trucks idle
        and waiting for work (virtual time waits for them).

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
            routes = min(routes, trucks_waiting)
        return routes + len(self._done_events) + len(self._holds)

    def unanswered(self) -> str:
        """What is outstanding, for an error message."""
        return (f"tasks without routes {sorted(self._awaiting_routes)}, without "
                f"'done' {sorted(self._done_events)}, trucks held for foreign "
                f"routes {sorted(self._holds)}")

    def resend_unanswered(self) -> None:
        """Send again each outstanding task not heard of for :data:`RESEND_S` (wall time)."""
        now = time.monotonic()
        for task_id in (*self._awaiting_routes, *self._done_events):
            if now - self._heard.get(task_id, now) >= RESEND_S:
                self._heard[task_id] = now
                log.info("task %s: no word from the dispatcher for %.0f s; sent again",
                         task_id, RESEND_S)
                self.link.send_task(self.tasks[task_id].task)

    def end_holds(self) -> None:
        """Let the clock go on past each hold whose wall time is up."""
        now = time.monotonic()
        for truck_id, deadline in list(self._holds.items()):
            if now >= deadline:
                del self._holds[truck_id]
                self._held_in_vain.add(truck_id)
                log.info("truck %s: no routes came for it; the clock goes on", truck_id)
