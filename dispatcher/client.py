"""An operator's client of the dispatchers over a :class:`~dispatcher.transport.Bus`.

What ``pitdispatch task``, ``terrain`` and ``trucks`` do (and the HTTP API
will): submit, follow, query and cancel haul tasks, edit the terrain and learn
what each dispatcher made of the edit, list the trucks. No Zenoh here: the CLI
hands in a Zenoh session, tests an in-memory one.

Every wait is bounded by ``timeout_s``. A dispatcher's Error reply is raised as
:class:`~dispatcher.errors.Answered` (its code kept); no answer in time as
:class:`~dispatcher.errors.NoAnswer` (``timeout``).

With several dispatchers, list replies are merged: a task in two replies is
the one with the higher epoch (then the later header); a truck is the reply of
the dispatcher that holds it. The list queries ask the bus for every reply
(``all_replies``: every dispatcher replies on the query's own key, and Zenoh's
default consolidation would keep one of them).
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime

from pydantic import BaseModel, ValidationError

from dispatcher.errors import Answered, BadRequest, NoAnswer
from dispatcher.points import cell_of_point
from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    TaskCancel,
    TaskList,
    TaskQuery,
    TaskState,
    TaskStatus,
    TerrainApplied,
    TerrainHistory,
    TerrainUpdate,
    TruckInfo,
    TruckList,
    decode,
    encode,
)
from dispatcher.transport import Bus, Reply
from planner.terrain import Terrain

__all__ = ["FINAL", "ConsoleClient", "Edit"]

FINAL: tuple[TaskState, ...] = ("done", "failed")
"""A task's statuses after which nothing changes."""


class Edit(BaseModel):
    """What became of a terrain update: each dispatcher's :class:`TerrainApplied`, and how
    many dispatchers were alive when it was sent."""

    update_id: str
    dispatchers_alive: int
    outcomes: tuple[TerrainApplied, ...]

    @property
    def version(self) -> str | None:
        """The terrain version after the update (the first dispatcher's that made one)."""
        return next((o.version_after for o in self.outcomes if o.version_after), None)

    @property
    def rerouted(self) -> list[str]:
        """Every truck some dispatcher planned a leg of again, by id."""
        return sorted({t for o in self.outcomes for t in o.rerouted})


class ConsoleClient:
    """The operator's operations on one site's dispatchers, over ``bus``."""

    def __init__(self, bus: Bus, keys: Keys, *, sender: str = "console",
                 timeout_s: float = 10.0) -> None:
        self.bus = bus
        self.keys = keys
        self.sender = sender
        self.timeout_s = timeout_s
        self._seq = itertools.count(1)

    def header(self) -> Header:
        return Header(sender=self.sender, seq=next(self._seq), stamp=datetime.now(UTC))

    # -- tasks ----------------------------------------------------------------------------
    def submit(self, task: HaulTask, terrain: Terrain | None = None) -> TaskStatus:
        """Put ``task``; return the first status a dispatcher publishes for it.

        With the site's ``terrain``, its origin and destination are checked
        first, so a name or a point the site does not have is refused here
        (``unknown_location``, ``out_of_bounds``: the planner's errors), not
        ``accepted`` and failed a moment later. A repeat of a known task with
        other content is refused on its ``refused`` key: raised as ``conflict``.
        """
        if terrain is not None:
            cell_of_point(terrain, task.origin, field="origin")
            cell_of_point(terrain, task.destination, field="destination")
        statuses: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        subs = [self.bus.subscribe(key, lambda k, p: statuses.put((k, p)))
                for key in (self.keys.task_status(task.task_id),
                            self.keys.task_refused(task.task_id))]
        try:
            self.bus.put(self.keys.task(task.task_id),
                         encode(task.model_copy(update={"header": self.header()})))
            key, payload = self._next(statuses, f"a status of task {task.task_id}")
        finally:
            for s in subs:
                s.close()
        status = decode(TaskStatus, payload)
        if key.endswith("/refused") and status.error is not None:
            raise Answered(status.error)
        return status

    def follow(self, task_id: str, *, timeout_s: float) -> Iterator[TaskStatus]:
        """The task's statuses as they come, from its current one, until ``done`` or
        ``failed``; raises ``timeout`` if it has not finished within ``timeout_s``."""
        statuses: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        sub = self.bus.subscribe(self.keys.task_status(task_id),
                                 lambda k, p: statuses.put((k, p)))
        deadline = time.monotonic() + timeout_s
        try:
            last = self.status(task_id)
            yield last
            while last.status not in FINAL:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NoAnswer(f"task {task_id} is still {last.status} after "
                                   f"{timeout_s:g} s")
                try:
                    _, payload = statuses.get(timeout=left)
                except queue.Empty:
                    continue
                status = decode(TaskStatus, payload)
                if _newer(status, last):
                    last = status
                    yield status
        finally:
            sub.close()

    def status(self, task_id: str) -> TaskStatus:
        """The latest status of ``task_id`` (``unknown_task`` raised if no dispatcher has it)."""
        (reply,) = self._ask(self.keys.task_status(task_id), b"", f"the status of {task_id}",
                             one=True)
        return decode(TaskStatus, reply.payload)

    def cancel(self, task_id: str, reason: str | None = None) -> TaskStatus:
        """Cancel ``task_id``: its final status (``failed``, code ``cancelled``)."""
        body = encode(TaskCancel(header=self.header(), task_id=task_id, reason=reason))
        (reply,) = self._ask(self.keys.task_cancel(task_id), body, f"the cancel of {task_id}",
                             one=True)
        return decode(TaskStatus, reply.payload)

    def tasks(self, status: Sequence[str] = (), limit: int = 100) -> list[TaskStatus]:
        """Every dispatcher's tasks, merged, newest first (at most ``limit``)."""
        try:
            query = TaskQuery(status=tuple(status), limit=limit)  # type: ignore[arg-type]
        except ValidationError as exc:
            raise BadRequest(str(exc.errors(include_url=False)[0]["msg"])) from exc
        merged: dict[str, TaskStatus] = {}
        for reply in self._ask(self.keys.tasks_query(), encode(query), "the task lists"):
            for t in decode(TaskList, reply.payload).tasks:
                known = merged.get(t.task_id)
                if known is None or _newer(t, known):
                    merged[t.task_id] = t
        newest = sorted(merged.values(), key=lambda t: t.header.stamp, reverse=True)
        return newest[:limit]

    # -- trucks ---------------------------------------------------------------------------
    def trucks(self) -> list[TruckInfo]:
        """Every truck, by id, as the dispatcher holding it sees it."""
        merged: dict[str, TruckInfo] = {}
        for reply in self._ask(self.keys.trucks_query(), b"", "the truck lists"):
            for t in decode(TruckList, reply.payload).trucks:
                if t.truck_id not in merged or (t.held and not merged[t.truck_id].held):
                    merged[t.truck_id] = t
        return [merged[k] for k in sorted(merged)]

    # -- terrain --------------------------------------------------------------------------
    def edit_terrain(self, update: TerrainUpdate) -> Edit:
        """Put ``update``; wait for what each dispatcher alive made of it.

        Returns once every dispatcher seen alive (by its liveliness token) has
        told its outcome: at least one must, within ``timeout_s``; one that stays
        silent past the wait is left out (``dispatchers_alive`` counts it).
        """
        alive: set[str] = set()
        lock = threading.Lock()

        def on_alive(key: str, up: bool) -> None:
            with lock:
                (alive.add if up else alive.discard)(key.rsplit("/", 1)[-1])

        told: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        subs = [self.bus.watch_alive(self.keys.alive_dispatchers_all(), on_alive),
                self.bus.subscribe(self.keys.terrain_applied_all(),
                                   lambda k, p: told.put((k, p)))]
        outcomes: dict[str, TerrainApplied] = {}
        deadline = time.monotonic() + self.timeout_s

        def all_told() -> bool:
            with lock:
                return bool(outcomes) and alive <= set(outcomes)

        try:
            self.bus.put(self.keys.terrain_updates(),
                         encode(update.model_copy(update={"header": self.header()})))
            while not all_told():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    _, payload = told.get(timeout=left)
                except queue.Empty:
                    break
                applied = decode(TerrainApplied, payload)
                if applied.update_id == update.update_id:
                    outcomes.setdefault(applied.dispatcher_id, applied)
        finally:
            for sub in subs:
                sub.close()
        if not outcomes:
            raise NoAnswer(f"no dispatcher said what it made of terrain update "
                           f"{update.update_id} within {self.timeout_s:g} s")
        with lock:
            n_alive = len(alive | set(outcomes))
        return Edit(update_id=update.update_id, dispatchers_alive=n_alive,
                    outcomes=tuple(outcomes[d] for d in sorted(outcomes)))

    def terrain_history(self) -> TerrainHistory:
        """The terrain edits applied, from the dispatcher that has applied the most."""
        replies = [decode(TerrainHistory, r.payload)
                   for r in self._ask(self.keys.terrain_history(), b"", "the terrain history")]
        return max(replies, key=lambda h: (h.entries[-1].seq if h.entries else 0,
                                           h.dispatcher_id))

    # -- the bus --------------------------------------------------------------------------
    def _ask(self, key: str, payload: bytes, what: str, *, one: bool = False) -> list[Reply]:
        """The ok replies of a get; the first Error reply raised; none at all: ``timeout``.

        ``one``: a single answer is wanted (the bus's default consolidation);
        otherwise every dispatcher's reply, to merge (``all_replies``).
        """
        replies = [r for r in self.bus.get(key, payload, timeout_s=self.timeout_s,
                                           all_replies=not one)
                   if r.ok or r.payload != b"Timeout"]
        if not replies:
            raise NoAnswer(f"no dispatcher answered {what} within {self.timeout_s:g} s "
                           f"(is one serving {self.keys.root}?)")
        errors = [r for r in replies if not r.ok]
        if errors and (one or len(errors) == len(replies)):
            raise Answered(_error_of(errors[0].payload))
        ok = [r for r in replies if r.ok]
        return ok[:1] if one else ok

    def _next(self, q: queue.SimpleQueue[tuple[str, bytes]], what: str) -> tuple[str, bytes]:
        try:
            return q.get(timeout=self.timeout_s)
        except queue.Empty:
            raise NoAnswer(f"no dispatcher published {what} within {self.timeout_s:g} s "
                           f"(is one serving {self.keys.root}?)") from None


def _newer(a: TaskStatus, b: TaskStatus) -> bool:
    """Whether status ``a`` supersedes ``b``: a higher epoch, else a later stamp."""
    return ((a.epoch or 0), a.header.stamp) > ((b.epoch or 0), b.header.stamp)


def _error_of(payload: bytes) -> Error:
    try:
        return decode(Error, payload)
    except ValidationError:
        return Error(code=ErrorCode.INTERNAL,
                     message=f"an undecodable error reply: {payload[:200]!r}")
