"""The dispatcher: one service over a Bus and a planner pool, its threads and its metrics.

Rooms (docs/ARCHITECTURE.md):

- :mod:`~dispatcher.service.routes`: route requests, on the transport's own
  thread (a ``direct`` queryable): answered from the cache, refused, or
  handed to the pool, whose thread sends the answer;
- :mod:`~dispatcher.service.tasks`: haul tasks, legs and trucks, on the
  control thread, which is the one place that publishes routes and statuses;
  it carries out :mod:`~dispatcher.service.assign` (which truck) and
  :mod:`~dispatcher.service.ownership` (which dispatcher);
- :mod:`~dispatcher.service.leases`: with a store, this dispatcher's leases,
  renewed on a thread of their own, each round's view posted to the control thread;
- :mod:`~dispatcher.service.terrain`: versions and swaps, on the control thread;
- this module: wiring, the control loop, the metrics thread.

The bus delivery thread only posts to the control inbox; the pool's threads
answer route requests and post planned task legs there too.

Nothing here imports Zenoh: the service is tested over the in-memory bus.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from dispatcher.errors import BadRequest, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import PlannerPool
from dispatcher.protocol import (
    Error,
    ErrorCode,
    Keys,
    TaskCancel,
    TaskQuery,
    TerrainApplied,
    TerrainHistory,
    TerrainHistoryEntry,
    TerrainUpdate,
    decode,
    encode,
)
from dispatcher.protocol.operator import MAX_LISTED
from dispatcher.route_cache import RouteCache
from dispatcher.service.leases import LeaseKeeper
from dispatcher.service.planning import Headers, Planning
from dispatcher.service.routes import RouteDesk
from dispatcher.service.tasks import TaskBook
from dispatcher.service.terrain import Swap, TerrainVersions, TerrainWorker, install
from dispatcher.site import Site
from dispatcher.store import Fenced, StoreError, TaskStore
from dispatcher.transport import Bus, Closeable, Query

__all__ = ["Dispatcher"]

log = logging.getLogger(__name__)


def utc_now() -> datetime:
    return datetime.now(UTC)


class Dispatcher:
    """The dispatch service over a :class:`~dispatcher.transport.Bus` and a planner pool.

    Parameters
    ----------
    site
        Terrain, vehicle profiles, fleet and planner defaults.
    bus, pool, cache, metrics
        Collaborators, owned by the caller (the caller closes the bus and pool).
    keys, dispatcher_id
        Key layout and this dispatcher's id (also its liveliness token).
    queue_bound
        Planning jobs in flight at most; past it a request gets ``overloaded``.
    max_expansions_cap, plan_timeout_s
        Server limits: a request's budget is clamped to them. A request that
        names no ``max_expansions`` gets the site's
        :meth:`~dispatcher.site.PlannerDefaults.expansion_budget` (then clamped).
    clock
        UTC clock for headers (injected for tests).
    store
        Where tasks, their statuses and legs and the terrain edit log are written
        before they are published, and read back by :meth:`start` after a
        restart (owned by the caller). None: nothing survives the process.
    truck_silence_s
        A task whose truck's liveliness token has been gone this long is taken off
        it (see :meth:`~dispatcher.service.tasks.TaskBook.on_tick`).
    progress_deadline_s
        A task whose truck is online but gets nowhere this long has its leg planned
        again; the second time, it is taken off the truck
        (:mod:`dispatcher.service.deadlines`).
    lease_ttl_s
        With a store: how long this dispatcher's leases last unrenewed
        (:mod:`dispatcher.service.leases`).
    request_timeout_s
        A route request still queued this long after it came (or past its own
        ``timeout_s``) is answered ``timeout`` without a search.
    finished_tasks_kept
        Finished tasks kept in memory; older ones leave it (a store still answers
        for them; without one their ids may be used again).

    The constructor only wires the parts; :meth:`start` declares everything on
    the bus and starts the threads.
    """

    def __init__(self, site: Site, bus: Bus, pool: PlannerPool, *, keys: Keys,
                 dispatcher_id: str, cache: RouteCache, metrics: DispatcherMetrics,
                 queue_bound: int = 256, max_expansions_cap: int | None = None,
                 plan_timeout_s: float = 2.0, metrics_interval_s: float = 1.0,
                 clock: Callable[[], datetime] = utc_now, store: TaskStore | None = None,
                 finished_tasks_kept: int = 1000, request_timeout_s: float = 10.0,
                 truck_silence_s: float = 30.0, progress_deadline_s: float = 120.0,
                 lease_ttl_s: float = 5.0) -> None:
        self.site = site
        self.bus = bus
        self.pool = pool
        self.keys = keys
        self.dispatcher_id = dispatcher_id
        self.metrics = metrics
        self.metrics_interval_s = metrics_interval_s
        self.store = store
        self.headers = Headers(dispatcher_id, clock)
        self.terrains = TerrainVersions(site.terrain)
        self.terrain_worker = TerrainWorker(
            site.terrain, pool, store, post=lambda swap: self._post("swap", (swap,)),
            count=self._count_terrain, told=self._tell_terrain, poll_s=lease_ttl_s / 4)
        self.history: deque[TerrainHistoryEntry] = deque(maxlen=MAX_LISTED)
        self._edits_applied = 0
        self.cache = cache
        self.planning = Planning(site, pool, queue_bound=queue_bound,
                                 max_expansions_cap=max_expansions_cap,
                                 plan_timeout_s=plan_timeout_s,
                                 request_timeout_s=request_timeout_s)
        self.routes = RouteDesk(planning=self.planning, terrains=self.terrains, cache=cache,
                                metrics=metrics, keys=keys, headers=self.headers,
                                retry=lambda q, t0: self._post("retry_plan", (q, t0)),
                                answers=lambda key: self.book.peers.answers_request(key))
        self.leases = (LeaseKeeper(store, dispatcher_id, [t.truck_id for t in site.fleet],
                                   ttl_s=lease_ttl_s, post=lambda v: self._post("leases", (v,)))
                       if store is not None else None)
        self.book = TaskBook(dispatcher_id=dispatcher_id, bus=bus, keys=keys,
                             planning=self.planning, terrains=self.terrains, cache=cache,
                             metrics=metrics, headers=self.headers, post=self._post,
                             store=store, leases=self.leases, finished_kept=finished_tasks_kept,
                             truck_silence_s=truck_silence_s, progress_s=progress_deadline_s)
        self._retries: list[tuple[Query, float]] = []  # requests waiting for a swap
        self._inbox: queue.SimpleQueue[tuple[str, tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._handles: list[Closeable] = []
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Catch up with the store, declare everything on the bus, start the threads.

        With a store, the terrain edit log is replayed first (so no request is
        answered on an older version than the newest stored edit; the terrain
        worker then follows the log, :class:`~dispatcher.service.terrain.TerrainWorker`), then this
        dispatcher joins through its leases: the first lease view, with the open
        tasks it claims (its own after a restart, a departed one's), is the
        first thing the control thread handles, before any message.
        """
        k = self.keys
        for swap in self.terrain_worker.replay():  # before any request is answered
            install(self.terrains, swap, self.cache)
        self.terrains.release(())
        log.info("dispatcher %s: terrain %s after the stored edits", self.dispatcher_id,
                 self.terrains.current.version)
        self.terrain_worker.start()
        self._threads = [threading.Thread(target=self._control_loop, name="dispatch-control",
                                          daemon=True),
                         threading.Thread(target=self._metrics_loop, name="dispatch-metrics",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        if self.leases is not None:
            self.leases.start()  # its first view is posted before any subscription

        def post(kind: str) -> Callable[..., None]:
            return lambda *args: self._post(kind, args)

        self._handles += [
            self.bus.watch_alive(k.alive_dispatchers_all(), post("dispatcher_alive")),
            self.bus.watch_alive(k.alive_trucks_all(), post("truck_alive")),
            self.bus.subscribe(k.tasks_all(), post("task")),
            self.bus.subscribe(k.truck_states_all(), post("state")),
            self.bus.subscribe(k.truck_trips_all(), post("trip")),
            self.bus.subscribe(k.terrain_updates(), self.terrain_worker.submit),
            self.bus.subscribe(k.task_status_all(), post("status")),
            self.bus.queryable(k.task_status_all(), self._on_status_query),
            self.bus.queryable(k.task_cancel_all(), post("cancel")),
            self.bus.queryable(k.tasks_query(), post("tasks_query")),
            self.bus.queryable(k.trucks_query(), post("trucks_query")),
            self.bus.queryable(k.terrain_history(), post("history_query")),
            self.bus.queryable(k.plan(), self.routes.on_query, direct=True),
            self.bus.token(k.alive_dispatcher(self.dispatcher_id)),
        ]
        log.info("dispatcher %s serving site %s (terrain %s) on %s", self.dispatcher_id,
                 self.site.name, self.terrains.current.version, k.root)

    def close_intake(self) -> None:
        """Withdraw the token, then stop taking requests and messages (idempotent)."""
        for h in reversed(self._handles):  # the token was declared last: it goes first
            h.close()
        self._handles.clear()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop intake, answer what is in flight, stop the threads.

        Planning jobs already accepted are waited for (at most ``timeout_s``).
        A pool reports a job done just before its callback runs, so an owner
        that wants every callback handled calls :meth:`close_intake`, closes
        the pool (which waits for its callbacks) and then calls ``stop``.
        """
        if self._stopping.is_set():
            return
        self.close_intake()
        deadline = time.monotonic() + timeout_s
        while self.pool.in_flight() > 0 and time.monotonic() < deadline:
            time.sleep(0.01)  # bounded drain of planning jobs already accepted
        self.terrain_worker.stop(max(0.1, deadline - time.monotonic()))
        self.planning.deadlines.stop()
        self._inbox.put(None)
        self._stopping.set()
        for t in self._threads:
            t.join(timeout=max(0.1, deadline - time.monotonic()))
        if self.leases is not None:  # given up: a survivor takes the trucks and tasks at once
            self.leases.stop()
        log.info("dispatcher %s stopped", self.dispatcher_id)

    # -- the control thread ------------------------------------------------------------------
    def _post(self, kind: str, args: tuple[Any, ...]) -> None:
        self._inbox.put((kind, args))

    def _control_loop(self) -> None:
        b = self.book
        handlers: dict[str, Callable[..., None]] = {
            "task": b.on_task, "state": b.on_state, "trip": b.on_trip, "status": b.on_status,
            "truck_alive": b.on_truck_alive, "dispatcher_alive": b.on_dispatcher_alive,
            "planned": b.on_planned, "candidates": b.on_candidates,
            "swap": self._on_swap, "leases": b.on_leases, "tick": b.on_tick,
            "retry_plan": self._retry_plan, "cancel": self._on_cancel,
            "tasks_query": self._on_tasks_query, "trucks_query": self._on_trucks_query,
            "history_query": self._on_history_query,
        }
        while True:
            item = self._inbox.get()
            if item is None:
                return
            kind, args = item
            try:
                handlers[kind](*args)
            except Fenced as exc:  # a task or a truck became another dispatcher's
                b.on_fenced(exc)
            except StoreError as exc:  # the database down or restarting: unavailable
                b.on_store_error(exc)
                err = to_error(exc, context=f"control {kind}")
                self.metrics.request(kind, err.code.value)
                self.metrics.error(err.code.value)
            except Exception as exc:
                err = to_error(exc, context=f"control {kind}")
                self.metrics.request(kind, err.code.value)
                self.metrics.error(err.code.value)

    def _on_swap(self, swap: Swap) -> None:
        """A new terrain version (the worker logged it and gave it to the pool): install it,
        then plan again the legs it touches, then the requests that waited for it."""
        install(self.terrains, swap, self.cache)
        self._edits_applied += 1
        self.history.append(TerrainHistoryEntry(
            seq=self._edits_applied, update=swap.update, version_before=swap.old.version,
            version_after=swap.new.version, changed_cells=swap.changed_cells,
            applied_at=self.headers.clock()))
        rerouted = self.book.replan_crossing(swap.touched)
        self.bus.put(self.keys.terrain_applied(self.dispatcher_id), encode(TerrainApplied(
            header=self.headers.next(), dispatcher_id=self.dispatcher_id,
            update_id=swap.update.update_id, outcome="applied",
            version_before=swap.old.version, version_after=swap.new.version,
            changed_cells=swap.changed_cells, rerouted=tuple(rerouted))))
        self.book.release_versions()
        if self.terrains.current is self.terrain_worker.latest:
            waiting, self._retries = self._retries, []
            for query, t0 in waiting:
                self.routes.on_query(query, t0, retried=True)

    def _retry_plan(self, query: Query, t0: float) -> None:
        """A request the pool refused for a newer terrain: again once that one is installed
        (the worker gives the pool a version before it posts the swap)."""
        if self.terrains.current is self.terrain_worker.latest:
            self.routes.on_query(query, t0, retried=True)
        else:
            self._retries.append((query, t0))

    def _tell_terrain(self, update: TerrainUpdate, outcome: str, error: Error | None) -> None:
        """An update that made no new version (the terrain worker's thread): say so."""
        version = self.terrain_worker.latest.version
        self.bus.put(self.keys.terrain_applied(self.dispatcher_id), encode(TerrainApplied(
            header=self.headers.next(), dispatcher_id=self.dispatcher_id,
            update_id=update.update_id, outcome=outcome,  # type: ignore[arg-type]
            version_before=version, version_after=version, error=error)))

    def _count_terrain(self, code: str) -> None:
        self.metrics.request("terrain", code)
        if code not in ("applied", "unchanged", "repeat"):
            self.metrics.error(code)

    def _on_status_query(self, query: Query) -> None:
        """``get .../tasks/{id}/status``: the latest TaskStatus, or ``unknown_task``.

        A task this dispatcher does not know is answered ``unknown_task`` by the
        one dispatcher that would handle its id (``ownership.task_owner``); the
        others end the query without an answer, so a querier gets one reply.
        """
        try:
            task_id = self.keys.chunk(query.key, 1)
            status = self.book.status_of(task_id)
        except Exception as exc:
            query.reply_err(encode(to_error(exc, context="status query")))
            return
        if status is not None:
            query.reply(self.keys.task_status(status.task_id), encode(status))
        elif self.book.answers_unknown(task_id):
            query.reply_err(encode(Error(code=ErrorCode.UNKNOWN_TASK,
                                         message=f"no task {task_id!r}", field="task_id")))
        else:
            query.finalize()

    # -- the operator's queries (control thread) --------------------------------------------
    def _on_cancel(self, query: Query) -> None:
        """``get tasks/{id}/cancel`` with a TaskCancel: the final status, or an Error."""
        try:
            cancel = decode(TaskCancel, query.payload)
            key_id = self.keys.chunk(query.key, 1)
            if cancel.task_id != key_id:
                raise BadRequest(f"task_id {cancel.task_id!r} differs from the key's "
                                 f"{key_id!r}", field="task_id")
            answer = self.book.cancel(cancel.task_id, cancel.reason)
        except (StoreError, Fenced) as exc:  # answered, then the control loop's to handle
            query.reply_err(encode(to_error(exc, context="cancel")))
            raise
        except Exception as exc:
            query.reply_err(encode(to_error(exc, context="cancel")))
            return
        if answer is None:
            query.finalize()
        elif isinstance(answer, Error):
            self.metrics.request("cancel", answer.code.value)
            query.reply_err(encode(answer))
        else:
            self.metrics.request("cancel", "cancelled")
            query.reply(query.key, encode(answer))  # zenoh drops a reply off the query's key

    def _on_tasks_query(self, query: Query) -> None:
        try:
            wanted = decode(TaskQuery, query.payload) if query.payload.strip() else TaskQuery()
        except Exception as exc:
            query.reply_err(encode(to_error(exc, context="tasks query")))
            return
        query.reply(query.key, encode(self.book.task_list(wanted)))

    def _on_trucks_query(self, query: Query) -> None:
        query.reply(query.key, encode(self.book.truck_list()))

    def _on_history_query(self, query: Query) -> None:
        entries = tuple(self.history)
        query.reply(query.key, encode(TerrainHistory(
            header=self.headers.next(), dispatcher_id=self.dispatcher_id,
            base_version=self.site.terrain.version, current_version=self.terrains.current.version,
            entries=entries, truncated=bool(entries) and entries[0].seq > 1)))

    # -- the metrics thread ------------------------------------------------------------------
    def _metrics_loop(self) -> None:
        while not self._stopping.wait(self.metrics_interval_s):
            self._post("tick", (time.monotonic(),))  # the task book's deadlines
            try:
                self.publish_metrics()
            except Exception as exc:
                to_error(exc, context="metrics")

    def publish_metrics(self) -> None:
        self.metrics.set_queue_depth(self.pool.in_flight())
        self.metrics.set_trucks_alive(self.book.trucks_alive())
        self.metrics.set_tasks_active(self.book.tasks_active())
        self.metrics.set_dispatchers_alive(self.book.peers.alive_count)
        if self.pool.fields is not None:
            f = self.pool.fields.status()
            self.metrics.set_fields(f.ready, f.pending, f.skipped, f.nbytes)
        snap = self.metrics.snapshot(self.headers.next(), self.terrains.current.version,
                                     self.pool.workers)
        self.bus.put(self.keys.metrics(self.dispatcher_id), encode(snap))
