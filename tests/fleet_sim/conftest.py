"""Fixtures: the real dispatcher in-process over an InMemoryBus (tests may import it)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import ThreadPool
from dispatcher.protocol import Keys
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.site import Site, builtin_site
from dispatcher.transport import InMemoryBus


@pytest.fixture(scope="session")
def demo_site() -> Site:
    return builtin_site("demo")


@pytest.fixture
def dispatcher_bus(demo_site: Site) -> Iterator[Callable[[], InMemoryBus]]:
    """Call it for a fresh dispatcher on a fresh network; returns a client bus on it."""
    started: list[tuple[Dispatcher, ThreadPool, InMemoryBus, InMemoryBus]] = []

    def make() -> InMemoryBus:
        bus = InMemoryBus()
        pool = ThreadPool(demo_site.terrain, workers=2)
        d = Dispatcher(demo_site, bus, pool, keys=Keys(), dispatcher_id="d1",
                       cache=RouteCache(1000), metrics=DispatcherMetrics("d1"))
        d.start()
        client = bus.connect()
        started.append((d, pool, bus, client))
        return client

    yield make
    for d, pool, bus, client in started:
        client.close()
        d.stop()
        pool.close()
        bus.close()
