"""One contract for both buses: :class:`InMemoryBus` and :class:`ZenohBus`.

Every test runs twice: over in-memory sessions made with ``connect()``, and
over Zenoh client sessions connected to a Python router on loopback (the
``zenoh_router`` fixture). Waits are events with timeouts; loops are bounded.

A Zenoh declaration takes a moment to reach the other sessions. :func:`settle`
waits for it without sleeping: it declares a probe subscriber after the
declarations to wait for, and puts on the probe key until one arrives (a
session's declarations reach the router, and the router's reach a client,
in order).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from bus_wait import settle

from dispatcher.transport import TIMEOUT, Bus, BusClosed, InMemoryBus, Query, Reply, key_matches

WAIT_S = 5.0  # the longest any event is waited for

NewBus = Callable[[], Bus]


@pytest.fixture(params=["memory", "zenoh"])
def new_bus(request: pytest.FixtureRequest) -> Iterator[NewBus]:
    """A factory of sessions on one network, closed after the test."""
    if request.param == "zenoh":
        yield request.getfixturevalue("zenoh_client")
        return
    buses: list[InMemoryBus] = []

    def make() -> Bus:
        bus = buses[0].connect() if buses else InMemoryBus()
        buses.append(bus)
        return bus

    yield make
    for bus in reversed(buses):
        bus.close()


class Inbox:
    """Collects handler calls with the thread each ran on; wait for a count with a timeout."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self.threads: set[int] = set()
        self.thread_types: set[type] = set()
        self._cond = threading.Condition()

    def add(self, item: Any) -> None:
        with self._cond:
            self.items.append(item)
            self.threads.add(threading.get_ident())
            self.thread_types.add(type(threading.current_thread()))
            self._cond.notify_all()

    def on_put(self, key: str, payload: bytes) -> None:
        self.add((key, payload))

    def on_alive(self, key: str, alive: bool) -> None:
        self.add((key, alive))

    def wait_for(self, pred: Callable[[list[Any]], bool], timeout: float = WAIT_S) -> list[Any]:
        with self._cond:
            assert self._cond.wait_for(lambda: pred(self.items), timeout), self.items
            return list(self.items)

    def wait_len(self, n: int, timeout: float = WAIT_S) -> list[Any]:
        return self.wait_for(lambda items: len(items) >= n, timeout)


# -- pub/sub -----------------------------------------------------------------------------
def test_puts_reach_exactly_the_matching_subscribers_in_order(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    one, many, own = Inbox(), Inbox(), Inbox()
    b.subscribe("p/*/state", one.on_put)
    b.subscribe("p/**", many.on_put)
    a.subscribe("p/**", own.on_put)  # a session also receives its own puts
    settle(a, b)
    keys = ["p/t0/state", "p/t1/state", "p/t1/other", "p/x", "p", "q/t1/state", "p/t2/a/state"]
    sent = [(keys[i % len(keys)], f"m{i}".encode()) for i in range(200)]
    end = ("p/end/state", b"end")
    for key, payload in [*sent, end]:
        a.put(key, payload)

    def expected(expr: str) -> list[tuple[str, bytes]]:
        return [m for m in [*sent, end] if key_matches(expr, m[0])]

    assert len(expected("p/*/state")) == 1 + 2 * 29  # 200 puts over 7 keys, plus the end
    for inbox, expr in ((one, "p/*/state"), (many, "p/**"), (own, "p/**")):
        got = inbox.wait_for(lambda items: end in items)
        assert got == expected(expr), expr


def test_a_closed_subscription_gets_nothing_more(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    gone, kept = Inbox(), Inbox()
    handle = b.subscribe("c/**", gone.on_put)
    b.subscribe("c/**", kept.on_put)
    settle(a, b)
    a.put("c/1", b"1")
    gone.wait_len(1)
    handle.close()
    handle.close()  # idempotent
    a.put("c/2", b"2")
    kept.wait_len(2)
    assert gone.items == [("c/1", b"1")]


def test_handlers_run_on_one_thread_the_bus_owns(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    calls = Inbox()
    b.subscribe("h/data/*", calls.on_put)
    b.watch_alive("h/alive/*", calls.on_alive)

    def on_query(q: Query) -> None:
        calls.add(("query", q.key))
        q.reply(q.key, b"ok")

    b.queryable("h/ask", on_query)
    settle(a, b)
    for i in range(20):
        a.put(f"h/data/{i}", b"x")
    token = a.token("h/alive/a")
    assert a.get("h/ask", b"", timeout_s=WAIT_S) == [Reply(True, "h/ask", b"ok")]
    calls.wait_for(lambda items: ("h/alive/a", True) in items and len(items) >= 22)
    token.close()
    calls.wait_for(lambda items: ("h/alive/a", False) in items)
    assert len(calls.threads) == 1, "one delivery thread for every kind of handler"
    assert threading.get_ident() not in calls.threads
    assert calls.thread_types == {threading.Thread}, "a thread the bus started, not adopted"


def test_a_direct_queryable_runs_off_the_delivery_thread(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    calls = Inbox()
    b.subscribe("d/data", calls.on_put)

    def on_query(q: Query) -> None:
        calls.add(("query", q.payload))
        q.reply(q.key, b"re:" + q.payload)

    b.queryable("d/ask", on_query, direct=True)
    settle(a, b)
    a.put("d/data", b"x")
    assert a.get("d/ask", b"1", timeout_s=WAIT_S) == [Reply(True, "d/ask", b"re:1")]
    items = calls.wait_len(2)
    assert ("query", b"1") in items and ("d/data", b"x") in items
    assert len(calls.threads) == 2, "the query ran on the transport's thread, not the bus's"
    handle = b.queryable("d/ask2", on_query, direct=True)
    settle(a, b)
    handle.close()
    settle(a, b, probe="probe/after-close")
    assert a.get("d/ask2", b"2", timeout_s=1.0) == []  # closed: never called again
    assert ("query", b"2") not in calls.items


# -- queries -----------------------------------------------------------------------------
def test_get_returns_the_reply_and_the_request_payload_arrives(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    seen = Inbox()

    def on_query(q: Query) -> None:
        seen.add((q.key, q.payload))
        q.reply(q.key, b"re:" + q.payload)

    b.queryable("g/plan/*", on_query)
    settle(a, b)
    assert a.get("g/plan/t1", b'{"to": "crusher"}') == [
        Reply(True, "g/plan/t1", b're:{"to": "crusher"}')]
    assert a.get("g/plan/t2", b"") == [Reply(True, "g/plan/t2", b"re:")]
    assert seen.items == [("g/plan/t1", b'{"to": "crusher"}'), ("g/plan/t2", b"")]


def test_reply_err_arrives_as_an_error_with_its_payload(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    b.queryable("e/plan", lambda q: q.reply_err(b'{"code": "no_route"}'))
    settle(a, b)
    assert a.get("e/plan", b"") == [Reply(False, None, b'{"code": "no_route"}')]


def test_a_reply_outside_the_querys_key_is_refused_and_the_get_ends_empty(
        new_bus: NewBus) -> None:
    """Zenoh refuses a reply on a key that does not intersect the query's (the querier
    gets nothing for it); the in-memory bus does the same, so such a bug shows in process."""
    a, b = new_bus(), new_bus()
    b.queryable("r/ask/*", lambda q: q.reply("r/elsewhere", b"lost"))
    b.queryable("r/fine/*", lambda q: q.reply(q.key, b"kept"))
    settle(a, b)
    assert a.get("r/ask/t1", b"", timeout_s=WAIT_S) == []
    assert a.get("r/fine/t1", b"", timeout_s=WAIT_S) == [Reply(True, "r/fine/t1", b"kept")]


def test_a_query_answered_later_from_another_thread_arrives(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    held: list[Query] = []
    handler_returned = threading.Event()

    def on_query(q: Query) -> None:
        held.append(q)
        handler_returned.set()

    def answer_later() -> None:
        if handler_returned.wait(WAIT_S):
            time.sleep(0.05)  # not synchronisation: make "later" really later than the return
            held[0].reply("l/plan", b"late")

    b.queryable("l/plan", on_query)
    settle(a, b)
    worker = threading.Thread(target=answer_later)
    worker.start()
    try:
        assert a.get("l/plan", b"", timeout_s=WAIT_S) == [Reply(True, "l/plan", b"late")]
    finally:
        worker.join(WAIT_S)
    held[0].reply("l/plan", b"twice")  # a second answer is ignored (and logged)


def test_get_with_no_queryable_returns_nothing_quickly(new_bus: NewBus) -> None:
    a = new_bus()
    t0 = time.monotonic()
    assert a.get("n/plan", b"", timeout_s=WAIT_S) == []
    assert time.monotonic() - t0 < 1.0


def test_a_query_never_answered_times_out(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    held: list[Query] = []
    b.queryable("t/plan", held.append)
    settle(a, b)
    t0 = time.monotonic()
    replies = a.get("t/plan", b"", timeout_s=0.5)
    elapsed = time.monotonic() - t0
    assert replies == [TIMEOUT]
    assert 0.4 <= elapsed < 2.0
    assert len(held) == 1


def test_same_key_replies_collapse_errors_do_not(new_bus: NewBus) -> None:
    """The dispatcher relies on this: two dispatchers answering one plan query."""
    a, b, c = new_bus(), new_bus(), new_bus()
    def replier(name: bytes) -> Callable[[Query], None]:
        return lambda q: q.reply("s/plan", name)

    def refuser(name: bytes) -> Callable[[Query], None]:
        return lambda q: q.reply_err(name)

    for bus, name in ((b, b"b"), (c, b"c")):
        bus.queryable("s/plan", replier(name))
        bus.queryable("s/fail", refuser(name))
    settle(a, b)
    settle(a, c)
    replies = a.get("s/plan", b"")
    assert len(replies) == 1 and replies[0].ok and replies[0].key == "s/plan"
    assert replies[0].payload in (b"b", b"c")
    errors = a.get("s/fail", b"")
    assert len(errors) == 2 and set(errors) == {Reply(False, None, b"b"), Reply(False, None, b"c")}


def test_all_replies_keeps_every_same_key_reply(new_bus: NewBus) -> None:
    """The console relies on this: every dispatcher's list, each on the query's key."""
    a, b, c = new_bus(), new_bus(), new_bus()

    def lister(name: bytes) -> Callable[[Query], None]:
        return lambda q: q.reply(q.key, name)

    for bus, name in ((b, b"b"), (c, b"c")):
        bus.queryable("s/list", lister(name))
    settle(a, b)
    settle(a, c)
    replies = a.get("s/list", b"", timeout_s=WAIT_S, all_replies=True)
    assert sorted(replies, key=lambda r: r.payload) == [Reply(True, "s/list", b"b"),
                                                         Reply(True, "s/list", b"c")]
    assert len(a.get("s/list", b"", timeout_s=WAIT_S)) == 1  # the default still merges


def test_one_answer_and_one_hung_queryable_give_the_answer_and_one_timeout(
        new_bus: NewBus) -> None:
    a, b, c = new_bus(), new_bus(), new_bus()
    held: list[Query] = []
    b.queryable("m/plan", lambda q: q.reply("m/plan", b"b"))
    c.queryable("m/plan", held.append)
    settle(a, b)
    settle(a, c)
    replies = a.get("m/plan", b"", timeout_s=0.5)
    assert replies == [Reply(True, "m/plan", b"b"), TIMEOUT]


def test_a_get_that_times_out_ends_with_one_timeout_even_when_a_queryable_says_timeout(
        new_bus: NewBus) -> None:
    """Zenoh's router can time a get out too (seen in CI): its Timeout and the session's merge."""
    a, b, c = new_bus(), new_bus(), new_bus()
    held: list[Query] = []
    b.queryable("t/plan", lambda q: q.reply_err(b"Timeout"))
    c.queryable("t/plan", held.append)
    settle(a, b)
    settle(a, c)
    assert a.get("t/plan", b"", timeout_s=0.3) == [TIMEOUT]


def test_closing_the_answering_bus_finalizes_its_unanswered_queries(new_bus: NewBus) -> None:
    a, b = new_bus(), new_bus()
    got_query = threading.Event()
    held: list[Query] = []

    def on_query(q: Query) -> None:
        held.append(q)
        got_query.set()

    b.queryable("f/plan", on_query)
    settle(a, b)
    result: list[list[Reply]] = []
    getter = threading.Thread(target=lambda: result.append(a.get("f/plan", b"", timeout_s=10)))
    t0 = time.monotonic()
    getter.start()
    assert got_query.wait(WAIT_S)
    b.close()
    getter.join(WAIT_S)
    assert result == [[]], "no answer and no timeout: the query was finalized"
    assert time.monotonic() - t0 < WAIT_S
    held[0].reply("f/plan", b"too late")  # ignored and logged, not raised


# -- liveliness ----------------------------------------------------------------------------
def test_watch_alive_sees_history_arrivals_and_departures(new_bus: NewBus) -> None:
    a, b, c = new_bus(), new_bus(), new_bus()
    first = a.token("v/alive/first")
    seen = Inbox()
    b.watch_alive("v/alive/*", seen.on_alive)
    seen.wait_for(lambda items: ("v/alive/first", True) in items)
    second = a.token("v/alive/second")
    c.token("v/alive/third")
    a.token("v/other/x")  # does not match
    seen.wait_for(lambda items: {("v/alive/second", True), ("v/alive/third", True)}
                  <= set(items))
    first.close()
    seen.wait_for(lambda items: ("v/alive/first", False) in items)
    c.close()  # closing the owning bus withdraws its tokens
    seen.wait_for(lambda items: ("v/alive/third", False) in items)
    second.close()
    events = seen.wait_for(lambda items: ("v/alive/second", False) in items)
    for key in ("v/alive/first", "v/alive/second", "v/alive/third"):
        assert [alive for k, alive in events if k == key] == [True, False], key
    assert all(key.startswith("v/alive/") for key, _ in events)


# -- close ---------------------------------------------------------------------------------
def test_close_is_idempotent_and_later_calls_raise_bus_closed(new_bus: NewBus) -> None:
    a = new_bus()
    a.subscribe("z/**", Inbox().on_put)
    a.token("z/alive/a")
    a.put("z/1", b"x")
    a.close()
    a.close()
    def ignore(*_args: object) -> None:
        pass

    calls: list[Callable[[], object]] = [
        lambda: a.put("z/1", b"x"),
        lambda: a.subscribe("z/**", ignore),
        lambda: a.queryable("z/q", ignore),
        lambda: a.get("z/q", b""),
        lambda: a.token("z/alive/b"),
        lambda: a.watch_alive("z/alive/*", ignore),
    ]
    for call in calls:
        with pytest.raises(BusClosed):
            call()
