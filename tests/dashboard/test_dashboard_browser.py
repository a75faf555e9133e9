"""The dashboard page in a real headless Chromium (Playwright, Debian's /usr/bin/chromium).

No sleeps: every wait is ``wait_for_function`` with a timeout on what the page
shows (its DOM and the ``window.__dash`` object the page script keeps).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import TRUCKS, header, wait_until
from PIL import Image

from dispatcher.dashboard import Dashboard
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import ThreadPool
from dispatcher.protocol import (
    Clearance,
    Keys,
    Metrics,
    Percentiles,
    Region,
    Route,
    TerrainOp,
    TerrainUpdate,
    TruckState,
    encode,
)
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.site import Site
from dispatcher.terrain_edit import apply_update
from dispatcher.transport import InMemoryBus

pytestmark = pytest.mark.browser

WAIT_MS = 20_000
POSITIONS_CHANGED = """prev => {
  const p = document.querySelector('#map').dataset.positions;
  return p && p !== '{}' && p !== prev;
}"""


def tile(page: Any, name: str) -> float | None:
    v = page.locator(f"#tile-{name}").get_attribute("data-value")
    return float(v) if v else None


def wait_tile_positive(page: Any, name: str) -> None:
    page.wait_for_function(
        "id => { const v = document.getElementById(id).dataset.value;"
        " return v !== '' && Number(v) > 0; }", arg=f"tile-{name}", timeout=WAIT_MS)


def check_screenshot(shot: Path, size: tuple[int, int]) -> None:
    assert shot.stat().st_size > 50_000, "screenshot too small: a blank page?"
    with Image.open(shot) as img:
        assert img.format == "PNG" and img.size == size
        colours = img.convert("RGB").getcolors(1 << 22)
    assert colours is not None and len(colours) > 500, "screenshot has too few colours"


def test_live_fleet_moves_and_tiles_fill(page: Any, live_fleet: Any, artifact_dir: Path) -> None:
    page.goto(live_fleet.dashboard.url)
    page.wait_for_function("() => window.__dash && window.__dash.connected", timeout=WAIT_MS)
    seen = [""]
    for _ in range(3):  # the first drawn positions, then two changes
        page.wait_for_function(POSITIONS_CHANGED, arg=seen[-1], timeout=WAIT_MS)
        seen.append(page.locator("#map").get_attribute("data-positions") or "")
    first, last = json.loads(seen[1]), json.loads(seen[3])
    moved = [t for t in last if t in first and last[t] != first[t]]
    assert moved, f"no truck moved between two reads: {first} -> {last}"

    for name in ("routes", "plan", "e2e", "plans"):  # the client's route requests feed e2e
        wait_tile_positive(page, name)
    assert page.locator("#tile-fields").get_attribute("data-value") != ""  # reported
    page.wait_for_function(f"() => Number(document.getElementById('tile-trucks')"
                           f".dataset.value) === {TRUCKS}", timeout=WAIT_MS)
    assert (tile(page, "queue") or 0) >= 0
    assert page.locator("#disp").inner_text().startswith("1 dispatcher online")
    assert page.locator("#banner").is_hidden()
    assert page.locator("#trucks tbody tr").count() == TRUCKS
    page.wait_for_function("() => [...document.querySelectorAll('#trucks td.gap')]"
                           ".some(td => td.dataset.method !== '')", timeout=WAIT_MS)
    page.wait_for_function("() => document.querySelectorAll('#tasks tbody tr').length > 0",
                           timeout=WAIT_MS)
    for table in ("trucks", "tasks"):  # at 1600 x 900 every column shows (no sideways scroll)
        assert page.evaluate("id => { const s = document.getElementById(id).parentElement;"
                             " return s.scrollWidth <= s.clientWidth; }", table), table
    # the charts have points, and routes are drawn for at least one truck
    page.wait_for_function("() => window.__dash.hist.filter(p => p.online).length >= 2",
                           timeout=WAIT_MS)
    assert page.evaluate("() => Object.keys(window.__dash.routes).length") > 0
    assert page.locator("#terrain").evaluate("img => img.complete && img.naturalWidth") > 0

    # an operator blocks a stretch of ground: the page loads the new map version
    update = TerrainUpdate(update_id="browser-slide", ops=(
        TerrainOp(op="block", region=Region(rect=(20, 150, 60, 170))),))
    new = apply_update(live_fleet.dashboard.map.terrain, update).terrain.version
    live_fleet.bus.put(live_fleet.keys.terrain_updates(), encode(update))
    page.wait_for_function(
        "v => { const img = document.getElementById('terrain'); return img.dataset.version === v"
        " && img.src.endsWith('v=' + v) && img.complete && img.naturalWidth > 0; }",
        arg=new, timeout=WAIT_MS)

    shot = artifact_dir / "dashboard_live.png"
    page.screenshot(path=str(shot))
    print(f"moved={moved} screenshot={shot}")
    check_screenshot(shot, (1600, 900))
    assert page.page_errors == []


@pytest.fixture
def restartable(dash_site: Site) -> Iterator[tuple[Dashboard, Any, Any]]:
    """A dashboard and two callables: start() a dispatcher 'd1', stop() it (again and again)."""
    net = InMemoryBus()
    keys = Keys("mine", dash_site.name)
    running: list[tuple[Dispatcher, ThreadPool, InMemoryBus]] = []

    def start() -> None:
        bus = net.connect()
        pool = ThreadPool(dash_site.terrain, workers=1)
        d = Dispatcher(dash_site, bus, pool, keys=keys, dispatcher_id="d1",
                       cache=RouteCache(100), metrics=DispatcherMetrics("d1"),
                       metrics_interval_s=0.2)
        d.start()
        running.append((d, pool, bus))

    def stop() -> None:
        d, pool, bus = running.pop()
        d.close_intake()
        pool.close()
        d.stop()
        bus.close()

    dash = Dashboard(net, keys, dash_site, port=0, push_s=0.1, sample_s=0.2)
    try:
        yield dash, start, stop
    finally:
        dash.close()
        while running:
            stop()
        net.close()


def test_dispatcher_restart_shows_offline_banner_and_a_gap(
        page: Any, restartable: tuple[Dashboard, Any, Any], artifact_dir: Path) -> None:
    dash, start, stop = restartable
    start()
    page.goto(dash.url)
    online = ("() => document.querySelector('#disp').textContent.startsWith('1 dispatcher')"
              " && document.querySelector('#banner').hidden")
    page.wait_for_function(online, timeout=WAIT_MS)
    page.wait_for_function("() => window.__dash.hist.some(p => p.online)", timeout=WAIT_MS)

    stop()
    page.wait_for_function("() => !document.querySelector('#banner').hidden && document"
                           ".querySelector('#banner').textContent.includes('offline since')",
                           timeout=WAIT_MS)
    assert page.locator("#disp").inner_text() == "dispatcher offline"
    assert page.locator("#tile-plan").get_attribute("data-value") == ""
    # a gap: null points after online ones
    page.wait_for_function("""() => { const h = window.__dash.hist;
        const i = h.findIndex(p => p.online);
        return i >= 0 && h.slice(i).some(p => !p.online && p.plan_p95 === null); }""",
                           timeout=WAIT_MS)
    shot = artifact_dir / "dashboard_offline.png"
    page.screenshot(path=str(shot))
    print(f"offline screenshot={shot}")

    start()  # the same id comes back (a restarted process)
    page.wait_for_function(online, timeout=WAIT_MS)
    page.wait_for_function("""() => { const h = window.__dash.hist;
        const gap = h.findIndex((p, i) => i > 0 && h[i - 1].online && !p.online);
        return gap > 0 && h.slice(gap).some(p => p.online); }""", timeout=WAIT_MS)
    assert "last outage" in page.locator("#lastgap").inner_text()
    wait_until(lambda: dash.open_streams == 1, 10, "one open stream")
    assert page.page_errors == []


def quality_metrics(did: str, uptime_s: float, *, quality: bool) -> bytes:
    """A Metrics message with known route-quality figures, or (``quality=False``) as a
    dispatcher older than them sends it: without those fields at all."""
    m = Metrics(header=header(did), dispatcher_id=did, uptime_s=uptime_s,
                terrain_version="v1", workers=2, plan_ms=Percentiles(count=3, p50=1.0,
                                                                    p95=2.0, p99=3.0),
                e2e_ms=Percentiles(count=0), cache_hits=0, cache_misses=3, queue_depth=0,
                nodes_expanded=10, routes_published=3, trucks_alive=0, tasks_active=0,
                plans={"search": 5, "field": 30, "landmarks": 3},
                gap_pct=Percentiles(count=12, p50=0.4, p95=2.5, p99=4.0), fields_ready=8,
                fields_pending=2, field_mb=12.5)
    body = json.loads(encode(m))
    if not quality:
        for name in ("plans", "gap_pct", "fields_ready", "fields_pending", "field_mb"):
            del body[name]
    return json.dumps(body).encode()


@pytest.fixture
def fed(dash_site: Site) -> Iterator[tuple[Dashboard, InMemoryBus, Callable[..., None]]]:
    """A dashboard, a publisher's session and ``feed(did, quality=...)``: from then on a
    dispatcher ``did`` is alive and sends its metrics every 0.2 s, as a dispatcher does."""
    net = InMemoryBus()
    pub = net.connect()
    keys = Keys("mine", dash_site.name)
    stop = threading.Event()
    threads: list[threading.Thread] = []
    tokens: list[Any] = []

    def feed(did: str, *, quality: bool) -> None:
        tokens.append(pub.token(keys.alive_dispatcher(did)))

        def publish() -> None:
            up = 1.0
            while True:
                pub.put(keys.metrics(did), quality_metrics(did, up, quality=quality))
                if stop.wait(0.2):
                    return
                up += 0.2

        t = threading.Thread(target=publish, name=f"test-metrics-{did}", daemon=True)
        t.start()
        threads.append(t)

    dash = Dashboard(net, keys, dash_site, port=0, push_s=0.1, sample_s=0.2)
    try:
        yield dash, pub, feed
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
        dash.close()
        for token in tokens:
            token.close()
        pub.close()
        net.close()


def tile_text(page: Any, name: str) -> str:
    return str(page.locator(f"#tile-{name}").inner_text())


def test_route_quality_tiles_show_the_fed_numbers_and_a_dash_when_absent(
        page: Any, fed: tuple[Dashboard, InMemoryBus, Callable[..., None]],
        artifact_dir: Path) -> None:
    dash, pub, feed = fed
    keys = dash.state.keys
    feed("d-old", quality=False)  # a dispatcher older than the route-quality figures
    page.goto(dash.url)
    page.wait_for_function("() => document.getElementById('tile-plan').dataset.value === '2'",
                           timeout=WAIT_MS)  # its metrics are shown...
    for name in ("gap", "plans", "fields"):  # ...but none of the figures it does not send
        assert tile_text(page, name) == "–"
        assert page.locator(f"#tile-{name}").get_attribute("data-value") == ""
        assert page.locator(f"#tile-{name}-sub").inner_text() == "not reported by the dispatcher"

    feed("d-new", quality=True)
    page.wait_for_function("() => document.getElementById('tile-plans').dataset.value === '38'",
                           timeout=WAIT_MS)
    page.wait_for_function("() => window.__dash.snap.metrics.dispatchers.length === 2",
                           timeout=WAIT_MS)
    assert tile_text(page, "gap") == "0.40 / 2.50 %"
    assert page.locator("#tile-gap").get_attribute("data-value") == "2.5"
    assert page.locator("#tile-gap-sub").inner_text() == "over 12 routes in 60 s"
    assert tile_text(page, "plans") == "search 5 · field 30 · landmarks 3"
    assert page.locator("#tile-plans-sub").inner_text() == (
        "38 since start · 87 % from distance fields (exact)")  # (30 + 3) / 38
    assert tile_text(page, "fields") == "8 / 2"
    assert page.locator("#tile-fields-sub").inner_text() == "ready / pending · 12.5 MB"
    # per dispatcher: the old one says it does not report
    assert page.locator("#tile-gap").get_attribute("title") == (
        "d-new: 0.40 / 2.50 % (12 routes)\nd-old: not reported")

    # a truck on a route with a known optimum, and one on an older dispatcher's route
    for truck, extra in (("truck-1", {"method": "field", "optimal_cost": 96.0,
                                      "gap_pct": 4.1666}), ("truck-2", {})):
        rid = f"r-{truck}"
        r = Route(header=header("d-new"), route_id=rid, revision=1, task_id=f"t-{truck}",
                  truck_id=truck, leg="haul", terrain_version="v1", algorithm="improved",
                  profile="loaded", optimal=False, waypoints=((100.0, 100.0, 0.0),
                                                              (300.0, 200.0, 0.0)),
                  length_m=224.0, cost=100.0, eta_s=60.0, max_grade_pct=3.0,
                  nodes_expanded=10, plan_ms=1.0, **extra)
        body = json.loads(encode(r))
        if not extra:
            del body["method"]
        pub.put(keys.truck_route(truck), json.dumps(body).encode())
        pub.put(keys.truck_state(truck), encode(TruckState(
            header=header(truck), truck_id=truck, x=150.0, y=120.0, status="hauling",
            loaded=True, payload_t=200.0, route_id=rid, revision=1, progress=0.3)))
        # the traffic desk's answer: truck-1 (standing) waits for the ramp, truck-2 is cleared
        pub.put(keys.truck_clearance(truck), encode(Clearance(
            header=header("d-new"), truck_id=truck, route_id=rid, revision=1, until_m=150.0,
            stop=(234.2, 167.1, 0.0), holds=("lane:haul-1:+",),
            waiting_for="single:ramp" if truck == "truck-1" else None)))
    page.wait_for_function("() => document.querySelectorAll('#trucks tbody td.gap').length === 2",
                           timeout=WAIT_MS)
    # the clearance layer: both stretches drawn, truck-1 ringed as waiting for the ramp
    page.wait_for_function("() => document.querySelector('#map').dataset.clearances === '2'",
                           timeout=WAIT_MS)
    assert json.loads(page.locator("#map").get_attribute("data-waiting") or "") == {
        "truck-1": "single:ramp"}
    assert page.locator("#trucks tr[data-waiting]").count() == 1
    assert page.locator("#mapinfo").inner_text() == "2 cleared · 1 waiting"
    page.wait_for_function("() => document.querySelector('#trucks tr[data-truck=\"truck-1\"]"
                           " td.gap').textContent === '4.17'", timeout=WAIT_MS)
    cell = page.locator('#trucks tr[data-truck="truck-1"] td.gap')
    assert (cell.get_attribute("data-method"), cell.get_attribute("title")) == (
        "field", "planned by field")
    old = page.locator('#trucks tr[data-truck="truck-2"] td.gap')
    assert (old.inner_text(), old.get_attribute("data-method")) == ("–", "")
    text = page.locator("body").inner_text()
    assert "NaN" not in text and "undefined" not in text and "null" not in text

    shot = artifact_dir / "dashboard_quality.png"
    page.screenshot(path=str(shot))
    print(f"quality screenshot={shot}")
    check_screenshot(shot, (1600, 900))
    assert page.page_errors == []
