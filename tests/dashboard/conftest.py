"""Fixtures for the dashboard tests: a fake clock, message builders, a live fleet, a browser.

``live_fleet`` is the real thing in one process: the dispatcher (``in_process``,
thread pool) on an InMemoryBus, a fleet_sim Simulation paced at ``SPEEDUP`` x
real time on the same bus, a client asking for routes now and then, and a
:class:`~dispatcher.dashboard.Dashboard` on 127.0.0.1 (port 0) listening there.

``browser``/``page`` drive Debian's Chromium through Playwright
(/work/shared/BROWSER.md). Whether browser tests run at all is decided in
tests/conftest.py (they are deselected, with one line in the summary, only
when no Chromium is installed and neither CI=true nor REQUIRE_BROWSER=1 is
set); here a missing or broken browser is always a failure.
"""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import SIM_S, SPEEDUP, TRUCKS

from dispatcher.dashboard import Dashboard
from dispatcher.protocol import Keys, Point, RouteRequest, encode
from dispatcher.site import Site, builtin_site
from dispatcher.transport import Bus

ROUTE_REQUESTS = 40  # bounded: the client stops after this many
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-sync", "--disable-background-networking",
                 "--disable-component-update", "--disable-dev-shm-usage"]


@pytest.fixture(scope="session")
def dash_site() -> Site:
    return builtin_site("demo")


@dataclass
class LiveFleet:
    dashboard: Dashboard
    bus: Bus
    keys: Keys
    sim_thread: threading.Thread
    errors: list[BaseException]


def _ask_routes(bus: Bus, keys: Keys, stop: threading.Event) -> None:
    """A client asking for routes between named locations (bounded in count and time)."""
    pairs = [("park", "shovel-1"), ("shovel-2", "crusher"), ("shovel-1", "crusher"),
             ("shovel-3", "dump-1")]
    for i in range(ROUTE_REQUESTS):
        if stop.wait(0.2):
            return
        a, b = pairs[i % len(pairs)]
        req = RouteRequest(request_id=f"dash-rq-{i}", start=Point(location=a),
                           goal=Point(location=b), profile="loaded")
        bus.get(keys.plan(), encode(req), timeout_s=5.0)


@pytest.fixture
def live_fleet(dash_site: Site) -> Iterator[LiveFleet]:
    from dispatcher.server import in_process
    from fleet_sim.config import ShiftPlan, trucks_from_site
    from fleet_sim.link import BusLink
    from fleet_sim.model import Simulation

    keys = Keys("mine", dash_site.name)
    errors: list[BaseException] = []
    with in_process(dash_site, prefix=keys.prefix) as bus:
        dash = Dashboard(bus, keys, dash_site, port=0, push_s=0.2)
        plan = ShiftPlan.from_mapping(dash_site.shift, list(dash_site.terrain.locations))
        sim = Simulation(trucks_from_site(dash_site, TRUCKS), plan, BusLink(bus, keys), seed=3,
                         speedup=SPEEDUP, run_id=f"dash{os.getpid()}")

        def drive() -> None:
            try:
                sim.run(SIM_S, stop=stop_asking)
            except BaseException as exc:  # reported by the test's teardown
                errors.append(exc)

        stop_asking = threading.Event()  # ends the route client and the shift
        sim_thread = threading.Thread(target=drive, name="test-sim", daemon=True)
        asker = threading.Thread(target=_ask_routes, args=(bus, keys, stop_asking),
                                 name="test-route-client", daemon=True)
        sim_thread.start()
        asker.start()
        try:
            yield LiveFleet(dash, bus, keys, sim_thread, errors)
        finally:
            stop_asking.set()
            asker.join(timeout=10)
            sim_thread.join(timeout=30)
            dash.close()
    assert not sim_thread.is_alive(), "the simulation did not stop"
    assert not errors, errors


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        pytest.fail("Python package 'playwright' missing: pip install -e '.[dev]'", pytrace=False)
    exe = os.environ.get("CHROMIUM_PATH") or shutil.which("chromium")
    if not exe or not os.access(exe, os.X_OK):
        pytest.fail("no Chromium: apt-get install -y --no-install-recommends chromium "
                    "(or set CHROMIUM_PATH)", pytrace=False)
    with sync_playwright() as pw:
        try:  # launch() uses a fresh temporary --user-data-dir every run
            b = pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS,
                                   timeout=30_000)
        except Error as e:
            pytest.fail(f"Chromium at {exe} failed to start:\n{e.message[:1500]}",
                        pytrace=False)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    ctx = browser.new_context(viewport={"width": 1600, "height": 900})
    ctx.set_default_timeout(20_000)
    pg = ctx.new_page()
    pg.page_errors = []  # type: ignore[attr-defined]
    pg.on("pageerror", lambda e: pg.page_errors.append(str(e)))  # type: ignore[attr-defined]
    yield pg
    ctx.close()  # ends the SSE stream before the server stops


@pytest.fixture
def artifact_dir(tmp_path: Path) -> Path:
    """Where screenshots go: $DASHBOARD_ARTIFACTS if set (CI keeps it), else tmp_path."""
    where = os.environ.get("DASHBOARD_ARTIFACTS")
    out = Path(where) if where else tmp_path
    out.mkdir(parents=True, exist_ok=True)
    return out
