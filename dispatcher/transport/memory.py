"""An in-memory :class:`~dispatcher.transport.bus.Bus`: Zenoh's delivery rules, no network."""

from __future__ import annotations

import logging
import queue
import threading
import time
import weakref
from collections.abc import Callable

from dispatcher.transport.bus import TIMEOUT, Bus, BusClosed, Closeable, Query, Reply, key_matches

__all__ = ["InMemoryBus"]

log = logging.getLogger(__name__)

_MATCHED_KEYS = 4096
"""Keys whose matching subscriptions a network remembers at most."""


class _Handle:
    def __init__(self, on_close: Callable[[], None]) -> None:
        self._on_close = on_close
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._on_close()


class _MemoryQuery(Query):
    def __init__(self, key: str, payload: bytes) -> None:
        self.key = key
        self.payload = payload
        self.replies: list[Reply] = []
        self.done = threading.Event()
        self._lock = threading.Lock()

    def reply(self, key: str, payload: bytes) -> None:
        if not key_matches(self.key, key):  # as Zenoh: logged, and the query ends unanswered
            log.error("reply on %s refused: it is not within the query's key %s", key, self.key)
            self.finalize()
            return
        self._answer(Reply(True, key, payload))

    def reply_err(self, payload: bytes) -> None:
        self._answer(Reply(False, None, payload))

    def _answer(self, reply: Reply) -> None:
        with self._lock:
            if self.done.is_set():
                log.warning("query on %s answered twice (or after its bus closed); "
                            "answer ignored", self.key)
                return
            self.replies.append(reply)
            self.done.set()

    def finalize(self) -> None:
        """No answer will come (the answering bus closed): done, with no reply."""
        with self._lock:
            self.done.set()


class InMemoryBus(Bus):
    """A bus inside one process: same delivery rules as Zenoh, no network.

    Several :class:`InMemoryBus` objects made with :meth:`connect` share one
    "network" (subscriptions, queryables, tokens) but each has its own
    delivery thread, like separate sessions.

    A put reaches every matching session's queue at once (under the network's
    lock): once one subscriber has seen it, all have it queued.

    Like Zenoh's default consolidation, :meth:`get` merges ok replies that
    share a key (the first one is kept; with ``all_replies=True`` none are
    merged, as with Zenoh's ``ConsolidationMode.NONE``) and never merges errors; it returns
    the errors first, then the ok replies, then one :data:`TIMEOUT` when some
    queryable had not answered within ``timeout_s`` (a queryable's own error
    reply ``b"Timeout"`` merges into it, as on :class:`ZenohBus`).
    Closing a bus finalizes the queries it has not answered, as a Zenoh
    session's close does: their queriers stop waiting for them.
    """

    def __init__(self, _net: _Net | None = None) -> None:
        self._net = _net or _Net()
        self._inbox: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._handles: list[_Handle] = []
        self._queries: weakref.WeakSet[_MemoryQuery] = weakref.WeakSet()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="inmemory-bus", daemon=True)
        self._thread.start()

    def connect(self) -> InMemoryBus:
        """Another session on the same network."""
        return InMemoryBus(self._net)

    # delivery
    def _run(self) -> None:
        while True:
            job = self._inbox.get()
            if job is None:
                return
            try:
                job()
            except Exception:
                log.exception("bus handler raised")

    def _deliver(self, job: Callable[[], None]) -> bool:
        if self._closed:
            return False
        self._inbox.put(job)
        return True

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("bus is closed")

    def _declare(self, table: list[tuple[str, InMemoryBus, object]], entry: tuple[str,
                 InMemoryBus, object]) -> _Handle:
        with self._net.lock:
            table.append(entry)
            self._net.matched.clear()
        return self._handle_for(table, entry)

    def _handle_for(self, table: list[tuple[str, InMemoryBus, object]], entry: tuple[str,
                    InMemoryBus, object]) -> _Handle:
        def remove() -> None:
            with self._net.lock:
                if entry in table:
                    table.remove(entry)
                    self._net.matched.clear()

        handle = _Handle(remove)
        self._handles.append(handle)
        return handle

    # Bus API
    def put(self, key: str, payload: bytes) -> None:
        self._check_open()
        with self._net.lock:  # atomic: once any session has it, every matching one has
            for _, bus, handler in self._net.subscribers(key):
                bus._deliver(lambda h=handler: h(key, payload))  # type: ignore[misc]

    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None]) -> Closeable:
        self._check_open()
        return self._declare(self._net.subs, (key_expr, self, handler))

    def queryable(self, key_expr: str, handler: Callable[[Query], None], *,
                  direct: bool = False) -> Closeable:
        self._check_open()
        return self._declare(self._net.queryables, (key_expr, self, (handler, direct)))

    def get(self, key_expr: str, payload: bytes, timeout_s: float = 2.0, *,
            all_replies: bool = False) -> list[Reply]:
        self._check_open()
        with self._net.lock:
            targets = [(bus, h) for expr, bus, h in self._net.queryables
                       if key_matches(key_expr, expr) or key_matches(expr, key_expr)]
        queries = []
        for bus, entry in targets:
            handler: Callable[[Query], None]
            direct: bool
            handler, direct = entry  # type: ignore[misc]
            q = _MemoryQuery(key_expr, payload)
            queries.append(q)
            bus._queries.add(q)
            if direct and not bus._closed:
                try:
                    handler(q)  # on the querier's thread, as zenoh calls it on its own
                except Exception:
                    log.exception("bus handler raised")
            elif not bus._deliver(lambda h=handler, q=q: h(q)):  # type: ignore[misc]
                q.finalize()
        deadline = time.monotonic() + timeout_s
        timed_out = False
        for q in queries:
            if not q.done.wait(max(0.0, deadline - time.monotonic())):
                timed_out = True
        errors: list[Reply] = []
        oks: list[Reply] = []
        keys: set[str | None] = set()
        for q in queries:
            for r in list(q.replies):
                if r.ok:
                    if all_replies or r.key not in keys:
                        keys.add(r.key)
                        oks.append(r)
                elif r.payload == TIMEOUT.payload:
                    timed_out = True
                else:
                    errors.append(r)
        return errors + oks + ([TIMEOUT] if timed_out else [])

    def token(self, key: str) -> Closeable:
        self._check_open()
        with self._net.lock:  # deliveries under the lock keep history and events in order
            self._net.tokens.append(key)
            for expr, bus, h in self._net.watchers:
                if key_matches(expr, key):
                    bus._deliver(lambda h=h: h(key, True))  # type: ignore[misc]

        def withdraw() -> None:
            with self._net.lock:
                if key in self._net.tokens:
                    self._net.tokens.remove(key)
                for expr, bus, h in self._net.watchers:
                    if key_matches(expr, key):
                        bus._deliver(lambda h=h: h(key, False))  # type: ignore[misc]

        handle = _Handle(withdraw)
        self._handles.append(handle)
        return handle

    def watch_alive(self, key_expr: str, handler: Callable[[str, bool], None]) -> Closeable:
        self._check_open()
        with self._net.lock:  # history and registration at once: no token is missed
            for k in self._net.tokens:
                if key_matches(key_expr, k):
                    self._deliver(lambda k=k: handler(k, True))  # type: ignore[misc]
            entry = (key_expr, self, handler)
            self._net.watchers.append(entry)
        return self._handle_for(self._net.watchers, entry)

    def close(self) -> None:
        if self._closed:
            return
        for handle in reversed(self._handles):
            handle.close()
        self._closed = True
        for q in list(self._queries):
            q.finalize()
        self._inbox.put(None)
        self._thread.join(timeout=5)


class _Net:
    """What several in-memory sessions share."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: list[tuple[str, InMemoryBus, object]] = []
        self.queryables: list[tuple[str, InMemoryBus, object]] = []
        self.watchers: list[tuple[str, InMemoryBus, object]] = []
        self.tokens: list[str] = []
        # the subscriptions matching a key, as last computed (cleared when any changes)
        self.matched: dict[str, list[tuple[str, InMemoryBus, object]]] = {}

    def subscribers(self, key: str) -> list[tuple[str, InMemoryBus, object]]:
        """The subscriptions matching ``key`` (the caller holds :attr:`lock`)."""
        found = self.matched.get(key)
        if found is None:
            if len(self.matched) >= _MATCHED_KEYS:  # bounded: keys carry task ids
                self.matched.clear()
            found = self.matched[key] = [
                e for e in self.subs
                if (e[0] == key if "*" not in e[0] else key_matches(e[0], key))]
        return found
