"""End to end over real Zenoh on loopback: router, dispatcher, 3 simulated trucks."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import ThreadPool
from dispatcher.protocol import Keys
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.site import Site
from dispatcher.transport.zenoh_bus import ZenohBus
from fleet_sim.config import ShiftPlan, trucks_from_site
from fleet_sim.link import BusLink
from fleet_sim.model import Simulation


@pytest.fixture
def zenoh_dispatcher(demo_site: Site,
                     zenoh_client: Callable[[], ZenohBus]) -> Iterator[Callable[[], ZenohBus]]:
    pool = ThreadPool(demo_site.terrain, workers=2)
    d = Dispatcher(demo_site, zenoh_client(), pool, keys=Keys(), dispatcher_id="d1",
                   cache=RouteCache(1000), metrics=DispatcherMetrics("d1"))
    d.start()
    yield zenoh_client
    d.stop()
    pool.close()


def test_short_shift_over_zenoh(demo_site: Site,
                                zenoh_dispatcher: Callable[[], ZenohBus]) -> None:
    link = BusLink(zenoh_dispatcher(), Keys())
    assert link.wait_for_dispatcher(10.0) == "d1"
    plan = ShiftPlan.from_mapping(demo_site.shift, list(demo_site.terrain.locations))
    trucks = trucks_from_site(demo_site, 3)
    res = Simulation(trucks, plan, link, seed=1, run_id="e2e").run(1800)
    fleet = res.report()["fleet"]
    assert fleet["trips"] >= 3
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * trucks[0].payload_t)
    assert fleet["eta_error_pct"] < 0.5
