"""The dashboard's HTTP endpoints on a real uvicorn (127.0.0.1, port 0), read with httpx."""

from __future__ import annotations

import io
import json
import re
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from dash_helpers import header, wait_until
from PIL import Image

from dispatcher.dashboard import Dashboard
from dispatcher.dashboard.server import STATIC_DIR
from dispatcher.protocol import (
    Keys,
    Metrics,
    Region,
    TerrainOp,
    TerrainUpdate,
    TruckState,
    decode,
    encode,
)
from dispatcher.site import Site, builtin_site
from dispatcher.transport import InMemoryBus

KEYS = Keys("mine", "demo")


@pytest.fixture
def served(dash_site: Site) -> Iterator[tuple[Dashboard, InMemoryBus]]:
    bus = InMemoryBus()
    pub = bus.connect()
    dash = Dashboard(bus, KEYS, dash_site, port=0, push_s=0.05)
    try:
        yield dash, pub
    finally:
        dash.close()
        pub.close()
        bus.close()


def sse_events(resp: httpx.Response, limit: int = 500) -> Iterator[tuple[str, Any]]:
    """(event, parsed data) of a text/event-stream, at most ``limit`` events."""
    event, data, n = "message", "", 0
    for line in resp.iter_lines():
        if line == "":
            if data:
                yield event, json.loads(data)
                n += 1
                if n >= limit:
                    return
            event, data = "message", ""
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data += line[5:].strip()


def state_message(x: float) -> bytes:
    return encode(TruckState(header=header("truck-7"), truck_id="truck-7", x=x, y=5.0,
                             status="hauling", loaded=True, payload_t=220.0))


def test_page_and_every_asset_it_names_are_local(served: tuple[Dashboard, InMemoryBus]) -> None:
    dash, _ = served
    with httpx.Client(base_url=dash.url, timeout=10) as http:
        page = http.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        refs = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        assert "/static/vendor/uPlot.iife.min.js" in refs and "/terrain.png" in refs
        for ref in refs:
            assert ref.startswith("/") or ref.startswith("data:"), f"external asset {ref}"
            if ref.startswith("/"):
                assert http.get(ref).status_code == 200, ref
        js = http.get("/static/dashboard.js").text
        assert not re.search(r"https?://", js), "the page script must not fetch from outside"
        assert http.get("/healthz").text == "ok"
        assert http.get("/static/nope.js").status_code == 404
    assert (STATIC_DIR / "vendor" / "uPlot.LICENSE.txt").read_text().startswith("The MIT")


def test_terrain_png_covers_the_extent(served: tuple[Dashboard, InMemoryBus],
                                       dash_site: Site) -> None:
    dash, _ = served
    with httpx.Client(base_url=dash.url, timeout=10) as http:
        r = http.get("/terrain.png")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        state = http.get("/api/state").json()
    with Image.open(io.BytesIO(r.content)) as img:
        w, h = img.size
        colours = img.convert("RGB").getcolors(1 << 20)
    xmin, xmax, ymin, ymax = state["terrain"]["extent"]
    assert max(w, h) == 1000
    assert w / h == pytest.approx((xmax - xmin) / (ymax - ymin), rel=0.01)
    assert colours is not None and len(colours) > 100  # a shaded relief, not a flat fill
    t = dash_site.terrain
    assert state["terrain"]["version"] == t.version
    assert set(state["terrain"]["locations"]) == set(t.locations)


def test_the_map_follows_terrain_updates_to_the_dispatchers_version() -> None:
    """A real dispatcher and the dashboard on one bus take the same update: the page is told
    the new version, its picture shows the blocked cells dark, and the old one is kept."""
    from dispatcher.server import in_process

    # the demo without roads: on its roads this ground is off-limits, so the block is a no-op
    dash_site = builtin_site("demo", roads=False)
    rect = (20, 150, 60, 170)  # cells, inclusive: open ground outside the pit
    t = dash_site.terrain
    assert not t.blocked[rect[1]:rect[3] + 1, rect[0]:rect[2] + 1].any()
    with in_process(dash_site, prefix=KEYS.prefix) as bus, \
            Dashboard(bus, KEYS, dash_site, port=0, push_s=0.05) as dash, \
            httpx.Client(base_url=dash.url, timeout=10) as http:
        served = []

        def on_metrics(_key: str, payload: bytes) -> None:
            served.append(decode(Metrics, payload).terrain_version)

        handle = bus.subscribe(KEYS.metrics_all(), on_metrics)
        bad = TerrainUpdate(update_id="off-map", ops=(
            TerrainOp(op="block", region=Region(rect=(900, 900, 910, 910))),))
        bus.put(KEYS.terrain_updates(), encode(bad))
        wait_until(lambda: http.get("/api/state").json()["bad_messages"] == 1, 10,
                   "the off-map update to be refused")
        bus.put(KEYS.terrain_updates(), encode(TerrainUpdate(update_id="slide-1", ops=(
            TerrainOp(op="block", region=Region(rect=rect)),))))
        wait_until(lambda: served and served[-1] != t.version, 10,
                   "the dispatcher to serve a new terrain version")
        new = served[-1]
        wait_until(lambda: http.get("/api/state").json()["terrain"]["version"] == new, 10,
                   "the map to show the dispatcher's version")
        handle.close()
        after, before = http.get(f"/terrain.png?v={new}"), http.get(f"/terrain.png?v={t.version}")
        assert after.status_code == before.status_code == 200
        assert http.get("/terrain.png?v=0000").status_code == 404
        assert http.get("/terrain.png").content == after.content  # the newest

    def rect_mean(png: bytes) -> float:
        with Image.open(io.BytesIO(png)) as img:
            w, h = img.size
            grey = img.convert("L")
            xmin, xmax, ymin, ymax = t.extent
            x0, y0, _ = t.world(rect[0], rect[1])
            x1, y1, _ = t.world(rect[2], rect[3])
            box = (round((x0 - xmin) / (xmax - xmin) * w), round((ymax - y1) / (ymax - ymin) * h),
                   round((x1 - xmin) / (xmax - xmin) * w), round((ymax - y0) / (ymax - ymin) * h))
            return float(np.asarray(grey.crop(box), dtype=np.float64).mean())

    assert rect_mean(after.content) < 0.5 * rect_mean(before.content)


def test_api_state_reflects_the_bus(served: tuple[Dashboard, InMemoryBus]) -> None:
    dash, pub = served
    pub.put(KEYS.truck_state("truck-7"), state_message(42.0))
    assert dash.state.wait_for(lambda s: bool(s["trucks"]), 10) is not None
    with httpx.Client(base_url=dash.url, timeout=10) as http:
        body = http.get("/api/state").json()
    assert body["site"] == "demo" and body["online"] is False and body["ever_online"] is False
    (truck,) = body["trucks"]
    assert (truck["truck_id"], truck["x"], truck["status"], truck["payload_t"]) == (
        "truck-7", 42.0, "hauling", 220.0)
    assert isinstance(body["history"], list) and body["history"][0]["online"] is False
    assert body["routes"] == {}


def test_sse_pushes_state_history_and_changes(served: tuple[Dashboard, InMemoryBus]) -> None:
    dash, pub = served
    with httpx.Client(base_url=dash.url, timeout=10) as http, \
            http.stream("GET", "/events") as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        events = sse_events(resp)
        kinds: list[str] = []
        for kind, data in events:  # on connect: the state, then the history so far
            kinds.append(kind)
            if kind == "history":
                assert data and all("seq" in p and "routes_per_s" in p for p in data)
                break
        assert kinds[0] == "state" and "history" in kinds
        wait_until(lambda: dash.open_streams == 1, 10, "the stream to be counted")
        pub.put(KEYS.truck_state("truck-7"), state_message(17.5))
        for kind, data in events:
            if kind == "state" and data["trucks"] and data["trucks"][0]["x"] == 17.5:
                break
        else:
            pytest.fail("the stream ended before the truck's state came")
    # the client went away: the server's stream ends too
    wait_until(lambda: dash.open_streams == 0, 10, "the server to end the stream")


def test_close_ends_open_streams(dash_site: Site) -> None:
    bus = InMemoryBus()
    dash = Dashboard(bus, KEYS, None, port=0, push_s=0.05)
    ended = threading.Event()
    got: list[str] = []

    def listen() -> None:
        with httpx.Client(base_url=dash.url, timeout=15) as http, \
                http.stream("GET", "/events") as resp:
            for kind, _ in sse_events(resp):
                got.append(kind)
        ended.set()

    reader = threading.Thread(target=listen, daemon=True)
    reader.start()
    wait_until(lambda: dash.open_streams == 1 and bool(got), 10, "an open stream")
    dash.close()
    assert ended.wait(10), "the SSE stream did not end on shutdown"
    reader.join(timeout=10)
    assert dash.open_streams == 0
    assert all(not t.is_alive() for t in dash._threads)
    with pytest.raises(httpx.ConnectError):
        httpx.get(dash.url, timeout=2)
    bus.close()


def test_no_terrain_gives_404_and_a_taken_port_a_connection_error() -> None:
    bus = InMemoryBus()
    with Dashboard(bus, KEYS, None, port=0) as dash:
        assert httpx.get(dash.url + "terrain.png", timeout=10).status_code == 404
        with pytest.raises(ConnectionError, match="cannot serve the dashboard"):
            Dashboard(bus, KEYS, None, port=dash.port)
    bus.close()
