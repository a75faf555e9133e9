"""The console's list queries over Zenoh with two dispatchers serving one site.

Two in-process :class:`~dispatcher.service.Dispatcher` objects on client sessions
of one Python router on loopback (the ``zenoh_router`` / ``zenoh_client``
fixtures: explicit port, multicast scouting off) each hold half the demo fleet
(the documented self-selection) and one task; the :class:`ConsoleClient` on a
third session must list the union. Every dispatcher replies on the query's own
key, so this holds only when the get keeps every reply (Zenoh's default
consolidation keeps one: the bug of STATUS.md "Known bug"). No truck is alive, so
nothing is planned. Waits are events with timeouts; loops are bounded.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Iterator

import pytest
from bus_wait import settle

from dispatcher.client import ConsoleClient
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import ThreadPool
from dispatcher.protocol import HaulTask, Keys, Metrics, Point, TaskStatus, decode, encode
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.service.ownership import task_owner, truck_owner
from dispatcher.site import builtin_site
from dispatcher.transport import Bus

KEYS = Keys("mine", "demo")
SITE = builtin_site("demo", roads=False)
IDS = ("d1", "d2")
WAIT_S = 60.0  # the longest any event is waited for (a busy CI machine)


class Seen:
    """Messages from a subscription; wait for a condition on them, with a timeout."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._cond = threading.Condition()

    def on_put(self, _key: str, payload: bytes) -> None:
        with self._cond:
            self.items.append(payload)
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[list[bytes]], bool], what: str) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: pred(self.items), WAIT_S), \
                f"no {what} within {WAIT_S:g} s"


@pytest.fixture
def two_dispatchers(zenoh_client: Callable[[], Bus]) -> Iterator[Bus]:
    """Two dispatchers (d1, d2) on one router, each seeing the other; yields a console
    session whose gets reach both."""
    console = zenoh_client()
    metrics = Seen()
    console.subscribe(KEYS.metrics_all(), metrics.on_put)
    started: list[tuple[Dispatcher, ThreadPool]] = []
    buses: list[Bus] = []
    try:
        for d in IDS:
            bus = zenoh_client()
            site = dataclasses.replace(SITE, terrain=SITE.terrain.replace())
            pool = ThreadPool(site.terrain, workers=1)
            dispatcher = Dispatcher(site=site, bus=bus, pool=pool, keys=KEYS, dispatcher_id=d,
                                    cache=RouteCache(100), metrics_interval_s=0.1,
                                    metrics=DispatcherMetrics(d, process_metrics=False))
            dispatcher.start()
            started.append((dispatcher, pool))
            buses.append(bus)
        # a token reaches each dispatcher in its own time: wait until each sees the other
        metrics.wait_for(lambda items: {m.dispatcher_id for m in map(_metrics, items)
                                        if m.dispatchers_alive == len(IDS)} == set(IDS),
                         "Metrics of each dispatcher seeing the other")
        for bus in buses:
            settle(console, bus)  # its queryables are routed for the console's gets
        yield console
    finally:
        for dispatcher, pool in reversed(started):
            dispatcher.stop()
            pool.close()


def _metrics(payload: bytes) -> Metrics:
    return decode(Metrics, payload)


def test_the_console_lists_the_trucks_and_tasks_of_both_dispatchers(
        two_dispatchers: Bus) -> None:
    console = two_dispatchers
    fleet = [t.truck_id for t in SITE.fleet]
    assert {truck_owner(t, IDS) for t in fleet} == set(IDS)  # each holds some trucks
    tasks: dict[str, str] = {}  # one unnamed task for each dispatcher, by owner
    for i in range(100):
        tasks.setdefault(task_owner(f"list-{i}", None, fleet, IDS), f"list-{i}")
        if len(tasks) == len(IDS):
            break
    assert set(tasks) == set(IDS)
    statuses = Seen()
    console.subscribe(KEYS.task_status_all(), statuses.on_put)
    settle(console)
    for task_id in tasks.values():
        console.put(KEYS.task(task_id), encode(HaulTask(
            task_id=task_id, origin=Point(location="shovel-1"),
            destination=Point(location="crusher"))))
    # no truck is alive: each task waits, accepted, in its owner's book
    statuses.wait_for(lambda items: {(s.header.sender, s.task_id, s.status) for s in
                                     (decode(TaskStatus, p) for p in items)}
                      >= {(d, t, "accepted") for d, t in tasks.items()},
                      "accepted status of each task from its owner")

    client = ConsoleClient(console, KEYS, timeout_s=WAIT_S)
    trucks = client.trucks()
    assert [t.truck_id for t in trucks] == sorted(fleet)
    # each dispatcher says held only for its own half: all held means both replies merged
    assert [t.truck_id for t in trucks if not t.held] == []
    listed = client.tasks()
    assert sorted(t.task_id for t in listed) == sorted(tasks.values())
    assert {t.task_id: t.header.sender for t in listed} == {t: d for d, t in tasks.items()}
