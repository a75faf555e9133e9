"""The Zenoh implementation of :class:`dispatcher.transport.Bus`.

One :class:`ZenohBus` is one Zenoh session, opened from a JSON-able config
dict (:func:`router_config` and :func:`client_config` build the small ones
tests and the CLI need). This module and ``dispatcher.cli`` are the only
ones that import zenoh.

A Zenoh config file (JSON5 or YAML, zenohd's format: TLS and mTLS
certificates, user/password, access control, lease, ...) can be given as
``base_file``: the dict is applied on top of it. Four of the dict's keys
belong to pitdispatch (the mode, the listen and connect endpoints, multicast
scouting always off): a file that sets one of them to another value than
zenoh's default is refused with a message naming the key, rather than one
silently winning. The dict's other keys (a client's ``connect/timeout_ms`` and
``connect/retry``, a router's ``scouting/delay``) are pitdispatch's defaults:
a file that sets one keeps its own value. ``deploy/zenoh/`` has the files for
a site (README there).

Waiting for a router
--------------------
A client session started before its router waits for it with zenoh's own
retry: ``connect/timeout_ms`` (:func:`client_config`'s ``connect_timeout_s``)
bounds how long ``zenoh.open`` keeps trying, ``connect/retry`` how often (a
client gets :data:`CONNECT_RETRY` unless its config sets one; it also paces
reconnects after the router is lost). ``zenoh.open`` runs on a helper thread
and the constructor waits for it, so the calling thread still takes signals:
``KeyboardInterrupt`` (or any exception a signal handler raises) ends the
wait, and a session that opens after that is closed at once. If the session
is not open after :data:`WAIT_NOTICE_S`, one warning says what it waits for.
A router that refuses the session (TLS, credentials, access control) cannot be
told from one that is not there: the client waits the whole timeout.

Delivery
--------
Every subscriber, queryable and liveliness subscriber is declared with a
``Callback(..., indirect=False)``: zenoh calls it on its own network thread,
in the order the messages arrived, and it only converts the sample to plain
Python values and appends it to one bounded inbox. One delivery thread owned
by the bus drains the inbox and calls the handlers, one at a time, in that
global arrival order (a put and a query from the same sender stay in order,
which per-declaration ``indirect=True`` helper threads would not promise).

A queryable declared with ``direct=True`` skips the inbox: its handler runs
in the zenoh callback itself, on zenoh's thread (one thread hop less per query,
about 0.1-0.3 ms in Python). The dispatcher uses it for route requests, whose
handler only decodes, looks up, replies or hands the job to the planner pool.

When the inbox is full (``inbox_size`` items), the zenoh callback **waits**
for room: nothing is dropped, and the back-pressure propagates through the
router to a ``BLOCK`` publisher, as with a full ``FifoChannel``. A warning is
logged each second the wait lasts. Puts made *on* the delivery thread that
loop back to this session's own subscribers skip the bound (waiting there
would deadlock the thread that empties the inbox).

Errors
------
Errors from zenoh are translated here, once::

    RuntimeError
     └── BusClosed        any call after close() (or racing it)
    ValueError            a config zenoh refuses (or a config file that cannot be read or
                          sets a key pitdispatch owns), or a key expression it refuses
    ConnectionError       zenoh.open() failed: no router accepted the session within the
                          connect timeout, a listen endpoint in use, ...

Messages carry zenoh's text without the Rust source locations it appends
(`` at /root/.cargo/...rs:NN``).

Notes
-----
- ``scouting/multicast/enabled`` is always forced to ``false``: the bus only
  talks to the endpoints its config names.
- :meth:`ZenohBus.get` uses zenoh's default consolidation (AUTO, which acts
  as LATEST here): ok replies on the same key collapse into one, so two
  dispatchers answering the same plan query give the querier one reply.
  ``get(..., all_replies=True)`` uses ``ConsolidationMode.NONE`` instead: every
  ok reply is kept (the operator's list queries, which each dispatcher answers
  on the query's key with its own part).
  Error replies are never merged, except timeouts: when some queryable does
  not finalize in time, the get ends with one :data:`~dispatcher.transport.TIMEOUT`.
  Zenoh can give two (the router times the routed query out with the same
  deadline as the session, and both may arrive): the bus keeps one, last, as
  :class:`InMemoryBus` does. A queryable's own ``reply_err(b"Timeout")``
  cannot be told apart from these and is merged too.
- A query whose handler never answers is kept alive (so the querier sees
  ``Timeout``, as with a hung worker) for ``unanswered_query_ttl_s``, then
  finalized with a warning; close() finalizes all of them (queriers then see
  the replies so far, with no timeout).
- put() uses ``session.put`` with ``CongestionControl.BLOCK`` (reliable).
  Declaring a publisher costs about 0.2-0.5 ms, more than a few hundred
  session puts, and the dispatcher publishes on many distinct keys (one per
  task), so no publisher cache is kept.
- close() lets queued puts drain before closing the session: it sends one
  get to a key nobody serves and waits (``drain_timeout_s`` at most) for its
  final, which the router sends only after it has taken every earlier put.
  With an access-control list that denies this query, close() waits the
  full ``drain_timeout_s``.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from dispatcher.transport.bus import TIMEOUT, Bus, BusClosed, Closeable, Query, Reply

__all__ = ["CONNECT_RETRY", "WAIT_NOTICE_S", "ZenohBus", "client_config", "router_config"]

log = logging.getLogger(__name__)

_ENCODING = zenoh.Encoding.APPLICATION_JSON  # the bus carries the protocol's JSON messages
_FLUSH_KEY = "_pitdispatch/flush"


_OWNED = ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled")
"""The config keys pitdispatch sets itself; a config file may not give them other values."""

_WHOLE = ("connect/retry", "listen/retry")
"""Objects zenoh only takes whole (they are null by default: their fields cannot be set)."""

CONNECT_RETRY: dict[str, float] = {"period_init_ms": 100, "period_max_ms": 500,
                                   "period_increase_factor": 2}
"""A client's ``connect/retry`` unless its config sets one: first retry after 0.1 s, then
doubling up to 0.5 s (ZENOH.md: a restarted router is seen again in milliseconds, not the
default's 1-4 s)."""

WAIT_NOTICE_S = 0.5
"""A client session not open after this many seconds logs that it waits for its router
(an open with the router up takes a few milliseconds)."""

_SOURCE_LOCATION = re.compile(r"\s+at \S+?\.rs:\d+(?::\d+)?\.?")


def _zenoh_message(exc: zenoh.ZError) -> str:
    """Zenoh's error text without the source locations in it (`` at /root/.cargo/...rs:NN.``).

    >>> _zenoh_message(zenoh.ZError("bound to x: [x: in use at /r/a/tcp.rs:61.] at /r/b.rs:3."))
    'bound to x: [x: in use]'
    """
    return " ".join(_SOURCE_LOCATION.sub("", str(exc)).split())


def _open_config(cfg: dict[str, Any]) -> zenoh.Config:
    try:
        return zenoh.Config.from_json5(json.dumps(cfg))
    except zenoh.ZError as exc:
        raise ValueError(f"invalid zenoh config: {_zenoh_message(exc)}") from exc


def _leaves(tree: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in tree.items():
        if isinstance(v, dict) and f"{prefix}{k}" not in _WHOLE:
            yield from _leaves(v, f"{prefix}{k}/")
        else:
            yield f"{prefix}{k}", v


def _layer_config(cfg: dict[str, Any], path: Path) -> zenoh.Config:
    """The config file at ``path`` with the leaves of ``cfg`` inserted over it.

    An owned leaf (:data:`_OWNED`) the file sets otherwise is refused; any other
    leaf the file sets keeps the file's value.
    """
    try:
        zconfig = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config file {path}: {_zenoh_message(exc)}") from exc
    default = zenoh.Config()
    leaves = dict(_leaves(cfg))
    for key in _OWNED:
        given = zconfig.get_json(key)
        if given == default.get_json(key):
            continue
        ours = leaves.get(key)
        if ours is None or json.loads(given) != ours:
            raise ValueError(
                f"zenoh config file {path} sets {key} to {given}, but pitdispatch sets "
                f"{key} itself (to {json.dumps(ours)}: the --listen/--connect options or "
                f"settings, multicast scouting always off); remove it from the file")
    for key, value in leaves.items():
        if key not in _OWNED and zconfig.get_json(key) != default.get_json(key):
            continue  # the file's own choice (a timeout, a retry): ours is only a default
        try:
            zconfig.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config file {path}: cannot set {key}: "
                             f"{_zenoh_message(exc)}") from exc
    return zconfig


def router_config(listen: list[str]) -> dict[str, Any]:
    """A router-mode config listening exactly on ``listen`` (multicast scouting off).

    ``scouting/delay`` is 0: a router that connects nowhere has nothing to
    wait for, and zenoh's default makes every open take 0.5 s.

    >>> router_config(["tcp/127.0.0.1:7447"])["listen"]
    {'endpoints': ['tcp/127.0.0.1:7447']}
    """
    return {"mode": "router", "listen": {"endpoints": list(listen)},
            "scouting": {"multicast": {"enabled": False}, "delay": 0}}


def client_config(connect: list[str], *, connect_timeout_s: float = 0.0) -> dict[str, Any]:
    """A client-mode config connecting to the routers in ``connect`` (multicast scouting off).

    ``connect_timeout_s`` is how long opening the session waits for a router to
    accept it (``connect/timeout_ms``, see "Waiting for a router" above); 0, the
    default, fails at once when none does.

    >>> client_config(["tcp/127.0.0.1:7447"], connect_timeout_s=60)["connect"]
    {'endpoints': ['tcp/127.0.0.1:7447'], 'timeout_ms': 60000}
    """
    if not (math.isfinite(connect_timeout_s) and connect_timeout_s >= 0):
        raise ValueError(f"connect_timeout_s must be a number of seconds >= 0, got "
                         f"{connect_timeout_s!r}")
    return {"mode": "client",
            "connect": {"endpoints": list(connect),
                        "timeout_ms": math.ceil(connect_timeout_s * 1000)},
            "scouting": {"multicast": {"enabled": False}}}


def _client_wait_s(zconfig: zenoh.Config) -> float | None:
    """How long ``zenoh.open(zconfig)`` may wait for a router: 0 unless a client; None: forever.

    ``connect/timeout_ms`` is a number or one per mode; null is zenoh's default (0
    for a client); -1 waits forever.
    """
    mode = json.loads(zconfig.get_json("mode"))
    if mode != "client":
        return 0.0
    timeout = json.loads(zconfig.get_json("connect/timeout_ms"))
    if isinstance(timeout, dict):
        timeout = timeout.get("client")
    if timeout is None:
        return 0.0
    return None if timeout < 0 else timeout / 1000.0


def _endpoints(zconfig: zenoh.Config) -> str:
    return ", ".join(json.loads(zconfig.get_json("connect/endpoints"))) or "(none)"


def _open_session(zconfig: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(zconfig)`` on a helper thread; the calling thread waits, taking signals.

    Raises
    ------
    ConnectionError
        Zenoh could not open the session; a client's message names its endpoints.
    BaseException
        Whatever a signal handler raised meanwhile (``KeyboardInterrupt``): the
        session, should it open later, is closed by the helper thread.
    """
    wait_s = _client_wait_s(zconfig)
    outcome: list[zenoh.Session | zenoh.ZError] = []
    lock = threading.Lock()
    done = threading.Event()
    abandoned = False

    def open_() -> None:
        try:
            result: zenoh.Session | zenoh.ZError = zenoh.open(zconfig)
        except zenoh.ZError as exc:
            result = exc
        with lock:
            if abandoned:
                if isinstance(result, zenoh.Session):
                    result.close()
                return
            outcome.append(result)
        done.set()

    opener = threading.Thread(target=open_, name="zenoh-open", daemon=True)
    t0 = time.monotonic()
    try:
        opener.start()
        if not done.wait(WAIT_NOTICE_S) and wait_s != 0:
            log.warning("waiting %sfor a Zenoh router at %s; Ctrl-C to stop",
                        "" if wait_s is None else f"up to {wait_s:g} s ", _endpoints(zconfig))
        done.wait()
    except BaseException:
        with lock:
            abandoned = True
            left = list(outcome)
        for session in left:
            if isinstance(session, zenoh.Session):
                session.close()
        raise
    result = outcome[0]
    if isinstance(result, zenoh.Session):
        return result
    what = ("cannot open a zenoh session" if json.loads(zconfig.get_json("mode")) != "client"
            else f"cannot reach the Zenoh router at {_endpoints(zconfig)}")
    if wait_s and time.monotonic() - t0 >= 0.9 * wait_s:  # not an error zenoh gave at once
        raise ConnectionError(
            f"{what}: none accepted the session within {wait_s:g} s (is one running there? "
            f"a router that refuses the session, for its TLS, credentials or access control, "
            f"looks the same)"
        ) from result
    raise ConnectionError(f"{what}: {_zenoh_message(result)}") from result


# -- delivery ----------------------------------------------------------------------------
class _Declared:
    """A handle on one declared zenoh entity; after close() its handler is never called."""

    def __init__(self, bus: ZenohBus, entity: Any) -> None:
        self._bus = bus
        self._entity = entity
        self.active = True

    def close(self) -> None:
        if not self.active:
            return
        self.active = False
        self._bus._forget(self)
        try:
            self._entity.undeclare()
        except zenoh.ZError:  # the session is closed already: nothing left to withdraw
            log.debug("undeclare after session close", exc_info=True)
        self._entity = None


_Item = tuple[_Declared, Callable[..., None], tuple[Any, ...]]


class _Inbox:
    """A bounded FIFO of handler calls; producers wait for room, the owner thread never does."""

    def __init__(self, bound: int) -> None:
        self._items: deque[_Item] = deque()
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._not_full = threading.Condition(self._lock)
        self._bound = bound
        self._closed = False
        self.owner: int | None = None  # the delivery thread's ident

    def push(self, item: _Item) -> bool:
        """Queue one call; False (nothing queued) once closed."""
        with self._lock:
            if threading.get_ident() != self.owner:
                waited = 0
                while len(self._items) >= self._bound and not self._closed:
                    if not self._not_full.wait(1.0):
                        waited += 1
                        log.warning("bus inbox full (%d calls) for %d s: handlers too slow; "
                                    "zenoh delivery is blocked", self._bound, waited)
            if self._closed:
                return False
            self._items.append(item)
            self._not_empty.notify()
            return True

    def pop(self) -> _Item | None:
        """The next call, or None once closed (queued calls are then discarded)."""
        with self._lock:
            while not self._items and not self._closed:
                self._not_empty.wait()
            if self._closed:
                return None
            item = self._items.popleft()
            self._not_full.notify()
            return item

    def close(self) -> list[_Item]:
        with self._lock:
            self._closed = True
            left = list(self._items)
            self._items.clear()
            self._not_empty.notify_all()
            self._not_full.notify_all()
            return left


class _ZenohQuery(Query):
    """Holds the zenoh query until it is answered (or finalized by the bus)."""

    def __init__(self, bus: ZenohBus, query: zenoh.Query, seq: int) -> None:
        self.key = str(query.key_expr)
        payload = query.payload
        self.payload = payload.to_bytes() if payload is not None else b""
        self._bus = bus
        self._query: zenoh.Query | None = query
        self._seq = seq
        self._lock = threading.Lock()

    def reply(self, key: str, payload: bytes) -> None:
        self._answer(lambda q: q.reply(key, payload, encoding=_ENCODING), "reply")

    def reply_err(self, payload: bytes) -> None:
        self._answer(lambda q: q.reply_err(payload, encoding=_ENCODING), "reply_err")

    def _answer(self, send: Callable[[zenoh.Query], None], what: str) -> None:
        with self._lock:
            query, self._query = self._query, None
        if query is None:
            log.warning("query on %s answered twice, after it expired or after close; %s "
                        "ignored", self.key, what)
            return
        self._bus._settled(self._seq)
        try:
            send(query)
        except zenoh.ZError:
            log.exception("could not %s to the query on %s", what, self.key)
        finally:
            _finalize(query, self.key)

    def finalize(self) -> bool:
        """Finalize without an answer; False when it was answered already."""
        with self._lock:
            query, self._query = self._query, None
        if query is None:
            return False
        self._bus._settled(self._seq)
        _finalize(query, self.key)
        return True


def _finalize(query: zenoh.Query, key: str) -> None:
    try:
        query.drop()
    except zenoh.ZError:
        log.debug("finalizing the query on %s failed", key, exc_info=True)


# -- the bus -----------------------------------------------------------------------------
class ZenohBus(Bus):
    """A :class:`~dispatcher.transport.Bus` over one Zenoh session.

    Parameters
    ----------
    config
        A Zenoh config as a JSON-able dict (for example :func:`client_config`).
        It is copied; ``scouting/multicast/enabled`` is forced to ``false``; a
        client without ``connect/retry`` gets :data:`CONNECT_RETRY`.
    base_file
        A Zenoh config file that ``config`` is applied on top of (see the
        module docstring); None: zenoh's defaults.
    inbox_size
        Handler calls queued before zenoh's callbacks wait for room.
    drain_timeout_s
        How long close() waits for queued puts to reach the router.
    unanswered_query_ttl_s
        How long a query nobody answers is kept before it is finalized.

    Raises
    ------
    ValueError
        Zenoh refuses the config.
    ConnectionError
        The session could not be opened (no router accepted it within the config's
        ``connect/timeout_ms``, a listen port in use, ...).
    KeyboardInterrupt
        Or whatever a signal handler raises while the session opens (see "Waiting
        for a router" in the module docstring).

    Notes
    -----
    See the module docstring for the delivery thread, back-pressure,
    consolidation and close() semantics.
    """

    def __init__(self, config: dict[str, Any], *, base_file: str | os.PathLike[str] | None = None,
                 inbox_size: int = 10_000, drain_timeout_s: float = 2.0,
                 unanswered_query_ttl_s: float = 60.0) -> None:
        if inbox_size < 1:
            raise ValueError(f"inbox_size must be >= 1, got {inbox_size}")
        cfg = copy.deepcopy(config)
        cfg.setdefault("scouting", {}).setdefault("multicast", {})["enabled"] = False
        if cfg.get("mode", "peer") in ("router", "peer") and not cfg.get("listen", {}).get(
                "endpoints"):
            log.warning("zenoh %s config without listen/endpoints listens on all interfaces",
                        cfg.get("mode", "peer"))
        if cfg.get("mode") == "client":
            cfg.setdefault("connect", {}).setdefault("retry", dict(CONNECT_RETRY))
        zconfig = _open_config(cfg) if base_file is None else _layer_config(cfg, Path(base_file))
        self._session = _open_session(zconfig)
        self.zid = str(self._session.zid())
        self._drain_timeout_s = drain_timeout_s
        self._query_ttl_s = unanswered_query_ttl_s
        self._lock = threading.Lock()
        self._closed = False
        self._handles: dict[int, Closeable] = {}
        self._pending: OrderedDict[int, tuple[float, _ZenohQuery]] = OrderedDict()
        self._query_seq = 0
        self._published = False
        self._inbox = _Inbox(inbox_size)
        self._thread = threading.Thread(target=self._run, name=f"zenoh-bus-{self.zid[:8]}",
                                        daemon=True)
        self._thread.start()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # delivery
    def _run(self) -> None:
        self._inbox.owner = threading.get_ident()
        while (item := self._inbox.pop()) is not None:
            handle, handler, args = item
            if not handle.active:
                _drop_unanswered(args)
                continue
            try:
                handler(*args)
            except Exception:
                log.exception("bus handler raised")

    def _push(self, handle: _Declared, handler: Callable[..., None], *args: Any) -> None:
        if not self._inbox.push((handle, handler, args)):
            _drop_unanswered(args)

    def _register(self, handle: _Declared) -> _Declared:
        with self._lock:
            if self._closed:
                closed = True
            else:
                closed = False
                self._handles[id(handle)] = handle
        if closed:  # close() raced this declaration
            handle.close()
            raise BusClosed("bus is closed")
        return handle

    def _forget(self, handle: Closeable) -> None:
        with self._lock:
            self._handles.pop(id(handle), None)

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("bus is closed")

    def _zenoh_error(self, exc: zenoh.ZError, what: str) -> Exception:
        if self._closed or self._session.is_closed():
            return BusClosed("bus is closed")
        return ValueError(f"zenoh refused {what}: {_zenoh_message(exc)}")

    # queries
    def _new_query(self, query: zenoh.Query) -> _ZenohQuery:
        now = time.monotonic()
        expired: list[_ZenohQuery] = []
        with self._lock:
            self._query_seq += 1
            wrapper = _ZenohQuery(self, query, self._query_seq)
            self._pending[self._query_seq] = (now, wrapper)
            while self._pending:
                seq, (t0, old) = next(iter(self._pending.items()))
                if now - t0 < self._query_ttl_s:
                    break
                del self._pending[seq]
                expired.append(old)
        for old in expired:
            if old.finalize():
                log.warning("query on %s unanswered for %.1f s; finalized without a reply",
                            old.key, self._query_ttl_s)
        return wrapper

    def _settled(self, seq: int) -> None:
        with self._lock:
            self._pending.pop(seq, None)

    # Bus API
    def put(self, key: str, payload: bytes) -> None:
        self._check_open()
        try:
            self._session.put(key, payload, encoding=_ENCODING,
                              congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a put on {key!r}") from exc
        self._published = True

    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None]) -> Closeable:
        self._check_open()
        handle = _Declared(self, None)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._push(handle, handler, str(sample.key_expr), sample.payload.to_bytes())

        try:
            handle._entity = self._session.declare_subscriber(
                key_expr, zenoh.handlers.Callback(on_sample, indirect=False))
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a subscriber on {key_expr!r}") from exc
        return self._register(handle)

    def queryable(self, key_expr: str, handler: Callable[[Query], None], *,
                  direct: bool = False) -> Closeable:
        self._check_open()
        handle = _Declared(self, None)

        def on_query(query: zenoh.Query) -> None:
            self._push(handle, handler, self._new_query(query))

        def on_query_direct(query: zenoh.Query) -> None:
            wrapped = self._new_query(query)
            if not handle.active:
                wrapped.finalize()
                return
            try:
                handler(wrapped)
            except Exception:
                log.exception("bus handler raised")

        try:
            handle._entity = self._session.declare_queryable(
                key_expr, zenoh.handlers.Callback(on_query_direct if direct else on_query,
                                                  indirect=False))
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a queryable on {key_expr!r}") from exc
        return self._register(handle)

    def get(self, key_expr: str, payload: bytes, timeout_s: float = 2.0, *,
            all_replies: bool = False) -> list[Reply]:
        """Query and collect the replies (consolidation: see the module Notes).

        Never call it from a handler: this bus's own queryables could not be
        served while the delivery thread waits here.
        """
        self._check_open()
        replies: list[Reply] = []
        timed_out = False
        try:
            consolidation = (zenoh.ConsolidationMode.NONE if all_replies
                             else zenoh.ConsolidationMode.DEFAULT)
            for r in self._session.get(key_expr, payload=payload, encoding=_ENCODING,
                                       consolidation=consolidation, timeout=timeout_s):
                if r.ok is not None:
                    replies.append(Reply(True, str(r.ok.key_expr), r.ok.payload.to_bytes()))
                elif r.err is not None:
                    err = r.err.payload.to_bytes()
                    if err == TIMEOUT.payload:
                        timed_out = True
                    else:
                        replies.append(Reply(False, None, err))
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a get on {key_expr!r}") from exc
        if timed_out:
            replies.append(TIMEOUT)
        return replies

    def token(self, key: str) -> Closeable:
        self._check_open()
        try:
            token = self._session.liveliness().declare_token(key)  # the handle keeps it alive
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a liveliness token on {key!r}") from exc
        return self._register(_Declared(self, token))

    def watch_alive(self, key_expr: str, handler: Callable[[str, bool], None]) -> Closeable:
        self._check_open()
        handle = _Declared(self, None)

        def on_sample(sample: zenoh.Sample) -> None:
            self._push(handle, handler, str(sample.key_expr),
                       sample.kind == zenoh.SampleKind.PUT)

        try:
            handle._entity = self._session.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.Callback(on_sample, indirect=False), history=True)
        except zenoh.ZError as exc:
            raise self._zenoh_error(exc, f"a liveliness subscriber on {key_expr!r}") from exc
        return self._register(handle)

    def close(self) -> None:
        """Withdraw everything, drain queued puts, stop the delivery thread, close the session.

        Idempotent. Tokens go first, so watchers elsewhere see them gone at
        once; queries still unanswered are finalized without a reply.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles = list(self._handles.values())
        for handle in reversed(handles):
            handle.close()
        for _, _, args in self._inbox.close():
            _drop_unanswered(args)
        if threading.get_ident() != self._inbox.owner:
            self._thread.join(timeout=5.0)
        with self._lock:
            pending = [q for _, q in self._pending.values()]
            self._pending.clear()
        for query in pending:
            query.finalize()
        if self._published:
            self._drain()
        self._session.close()

    def _drain(self) -> None:
        """Wait until the router has taken every put queued before this call."""
        try:
            for _ in self._session.get(f"{_FLUSH_KEY}/{self.zid}", timeout=self._drain_timeout_s):
                pass
        except zenoh.ZError:
            log.debug("drain query failed", exc_info=True)


def _drop_unanswered(args: tuple[Any, ...]) -> None:
    """A query never handed to its handler is finalized now, not at its TTL."""
    if args and isinstance(args[0], _ZenohQuery):
        args[0].finalize()
