"""The dashboard page in a real headless Chromium (Playwright, Debian's /usr/bin/chromium).

No sleeps: every wait is ``wait_for_function`` with a timeout on what the page
shows (its DOM and the ``window.__dash`` object the page script keeps).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import TRUCKS, wait_until
from PIL import Image

from dispatcher.dashboard import Dashboard
from dispatcher.metrics import DispatcherMetrics
from dispatcher.pool import ThreadPool
from dispatcher.protocol import Keys, Region, TerrainOp, TerrainUpdate, encode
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

    for name in ("routes", "plan", "e2e"):  # the client's route requests feed e2e
        wait_tile_positive(page, name)
    page.wait_for_function(f"() => Number(document.getElementById('tile-trucks')"
                           f".dataset.value) === {TRUCKS}", timeout=WAIT_MS)
    assert (tile(page, "queue") or 0) >= 0
    assert page.locator("#disp").inner_text().startswith("1 dispatcher online")
    assert page.locator("#banner").is_hidden()
    assert page.locator("#trucks tbody tr").count() == TRUCKS
    page.wait_for_function("() => document.querySelectorAll('#tasks tbody tr').length > 0",
                           timeout=WAIT_MS)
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
