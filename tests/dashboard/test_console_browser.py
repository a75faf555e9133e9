"""The dashboard as a console, in a real headless Chromium (Playwright, Debian's /usr/bin/chromium).

A real dispatcher runs in process (``in_process``, demo site) on an in-memory
bus; the dashboard serves on 127.0.0.1 with a credentials file made here (an
operator, alice, and a viewer, bob); the test plays two trucks on the bus (a
liveliness token and an idle state each). In the browser an operator logs in,
creates a task from the form, drags a closure across its route on the map,
sees the route planned again around it and the outcome naming the truck,
reopens it, cancels the task with its button; bad input and refusals are read
as words in the page's message area. The oracle is the dispatcher itself,
asked over another bus session (:class:`dispatcher.client.ConsoleClient`).

No sleeps: every wait is ``wait_for_function`` (60 s) on the page's DOM and
``window.__dash`` (``__dash.console``: the session, the messages said, the
closures), or a bounded loop over the oracle.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import Fleet

from dispatcher.client import ConsoleClient
from dispatcher.credentials import load_credentials, password_entry
from dispatcher.dashboard import Dashboard
from dispatcher.protocol import HaulTask, Keys, Point
from dispatcher.server import in_process
from dispatcher.site import Site

pytestmark = pytest.mark.browser

KEYS = Keys("mine", "demo")
WAIT_MS = 60_000
WAIT_S = 60.0
PASSWORD = "open sesame 42"
CLOSURE_M = 10.0  # the radius dragged: big enough to need a detour, small enough to have one
VIEWER_REFUSAL = "bob is a viewer; this needs the operator role"


@dataclass
class Console:
    dashboard: Dashboard
    oracle: ConsoleClient


@pytest.fixture(scope="module")
def console(dash_site: Site, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    creds = tmp_path_factory.mktemp("console-creds") / "credentials.toml"
    creds.write_text(password_entry("alice", "operator", PASSWORD)
                     + password_entry("bob", "viewer", PASSWORD))
    with in_process(dash_site) as bus:
        net: Any = bus  # an InMemoryBus session: connect() gives more on the same network
        dash = Dashboard(net.connect(), KEYS, dash_site, port=0, push_s=0.1,
                         credentials=load_credentials(creds))
        oracle = ConsoleClient(net.connect(), KEYS, timeout_s=WAIT_S)
        fleet = Fleet(net.connect(), KEYS, dash_site)
        try:
            fleet.online("truck-1", "park")
            fleet.online("truck-2", "crusher")
            for _ in range(200):  # the states are on their way to the dispatcher (bounded)
                seen = {t.truck_id: t for t in oracle.trucks()}
                if all(seen[t].alive and seen[t].x is not None for t in ("truck-1", "truck-2")):
                    break
            else:
                raise AssertionError(f"the dispatcher never saw the test's trucks: {seen}")
            yield Console(dash, oracle)
        finally:
            fleet.close()
            dash.close()


# -- what the page says -------------------------------------------------------------------
def log_length(page: Any) -> int:
    return int(page.evaluate("() => window.__dash.console.log.length"))


def said(page: Any, since: int, action: str, ok: bool | None, text: str) -> dict[str, Any]:
    """The first message after the first ``since`` with this action and outcome whose text
    has ``text``; it must be shown in the page's message area too."""
    find = """([since, action, ok, text]) => window.__dash.console.log.slice(since).find(
        e => e.action === action && e.ok === ok && e.text.includes(text))"""
    try:
        page.wait_for_function(find, arg=[since, action, ok, text], timeout=WAIT_MS)
    except Exception as exc:
        log = page.evaluate("() => window.__dash.console.log.map(e => [e.action, e.ok, e.text])")
        raise AssertionError(f"the page never said {action}/{ok}: {text!r}; it said {log}") \
            from exc
    entry: dict[str, Any] = page.evaluate(find, [since, action, ok, text])
    shown = page.locator("#console-log .msg", has_text=entry["text"])
    assert shown.count() >= 1 and shown.first.is_visible(), entry
    return entry


def log_in(page: Any, name: str, password: str) -> None:
    page.fill("#login-name", name)
    page.fill("#login-password", password)
    page.click("#login")


def submit_task(page: Any, origin: str, destination: str, truck: str,
                priority: str = "0") -> int:
    since = log_length(page)
    page.select_option("#task-origin", origin)
    page.select_option("#task-destination", destination)
    page.select_option("#task-truck", truck)
    page.fill("#task-priority", priority)
    page.click("#task-submit")
    return since


# -- the map's transform, as the test computes it from the DOM ------------------------------
@dataclass(frozen=True)
class MapBox:
    left: float
    top: float
    width: float
    height: float
    extent: tuple[float, float, float, float]

    @property
    def m_per_px(self) -> float:
        return (self.extent[1] - self.extent[0]) / self.width

    def screen(self, x: float, y: float) -> tuple[float, float]:
        """Page coordinates (CSS px) of world ``(x, y)`` metres: north up."""
        xmin, xmax, ymin, ymax = self.extent
        return (self.left + (x - xmin) / (xmax - xmin) * self.width,
                self.top + (ymax - y) / (ymax - ymin) * self.height)


def map_box(page: Any) -> MapBox:
    page.wait_for_function("() => { const img = document.getElementById('terrain');"
                           " return img.complete && img.naturalWidth > 0 &&"
                           " window.__dash.snap && window.__dash.snap.terrain; }",
                           timeout=WAIT_MS)
    got = page.evaluate("""() => { const b = document.getElementById('map')
        .getBoundingClientRect(); return [b.left, b.top, b.width, b.height,
        window.__dash.snap.terrain.extent]; }""")
    return MapBox(got[0], got[1], got[2], got[3], tuple(got[4]))


def drag_circle(page: Any, box: MapBox, x: float, y: float, r_m: float) -> None:
    """Press at world ``(x, y)`` and drag ``r_m`` metres east, in "close an area" mode."""
    page.click("#close-mode")
    assert page.get_attribute("#close-mode", "aria-pressed") == "true"
    cx, cy = box.screen(x, y)
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + r_m / box.m_per_px, cy, steps=6)
    page.mouse.up()


def min_distance(points: list[list[float]], x: float, y: float) -> float:
    return min(math.hypot(p[0] - x, p[1] - y) for p in points)


def haul_of(page: Any, task_id: str, newer_than: int = 0) -> dict[str, Any]:
    """The haul route of ``task_id`` the page has, once its revision is past ``newer_than``."""
    find = """([task, rev]) => Object.values(window.__dash.routes).find(
        r => r.task_id === task && r.leg === 'haul' && r.revision > rev)"""
    page.wait_for_function(find, arg=[task_id, newer_than], timeout=WAIT_MS)
    route: dict[str, Any] = page.evaluate(find, [task_id, newer_than])
    return route


# -- the tests --------------------------------------------------------------------------------
def test_an_operator_creates_closes_across_the_route_reopens_and_cancels(
        page: Any, console: Console, dash_site: Site, artifact_dir: Path) -> None:
    oracle = console.oracle
    page.goto(console.dashboard.url)
    # with a credentials file the live view waits for a login (test_dashboard_login.py)
    page.wait_for_function("() => window.__dash.console && window.__dash.console.api === true"
                           " && window.__dash.locked === true", timeout=WAIT_MS)
    assert page.locator("#whoami").inner_text().startswith("not logged in")

    since = log_length(page)  # a wrong password, in words
    log_in(page, "alice", "not the password")
    said(page, since, "log in", False, "wrong name or password")
    since = log_length(page)
    log_in(page, "alice", PASSWORD)
    said(page, since, "log in", True, "logged in as alice (operator)")
    page.wait_for_function("() => window.__dash.snap", timeout=WAIT_MS)
    assert page.locator("#whoami").inner_text() == "alice · operator"
    assert page.locator("#login-form").is_hidden() and page.locator("#logout").is_visible()
    # the lists: every named location, and the fleet's trucks (from the API)
    origins = page.eval_on_selector_all("#task-origin option", "os => os.map(o => o.value)")
    assert sorted(origins) == sorted(dash_site.terrain.locations)
    page.wait_for_function("() => [...document.querySelectorAll('#task-truck option')]"
                           ".map(o => o.value).includes('truck-12')", timeout=WAIT_MS)

    # a task for truck-1 from the form: its status said, its route on the map
    since = submit_task(page, "shovel-1", "crusher", "truck-1")
    created = said(page, since, "new task", True, "shovel-1 → crusher, truck-1")
    task_id = created["task_id"]
    said(page, since, "task", None, f"task {task_id} assigned · truck-1")
    haul = haul_of(page, task_id)
    assert oracle.status(task_id).truck_id == "truck-1"

    # bad input, each said in words: a busy truck, a truck the fleet does not have (a list
    # gone stale), a priority out of range
    since = submit_task(page, "shovel-2", "dump-1", "truck-1")
    said(page, since, "task", False, f"truck truck-1 is busy with task {task_id}")
    page.evaluate("() => document.getElementById('task-truck').add(new Option('truck-99',"
                  " 'truck-99'))")
    since = submit_task(page, "shovel-2", "dump-1", "truck-99")
    said(page, since, "task", False, "unknown truck 'truck-99'; the fleet is truck-1")
    since = submit_task(page, "shovel-2", "dump-1", "", priority="101")
    said(page, since, "new task", False, "priority: Input should be less than or equal to 100")

    # a closure dragged across the middle of the haul: the haul is planned again around it
    box = map_box(page)
    mx, my = haul["points"][len(haul["points"]) // 2]  # a waypoint: the haul crosses the circle
    since = log_length(page)
    drag_circle(page, box, mx, my, CLOSURE_M)
    closed = said(page, since, "close", True, "re-routed: truck-1")
    assert "terrain " + closed["version"] + "; re-routed: truck-1" in closed["text"]
    (circle,) = page.evaluate("() => window.__dash.console.closures")
    assert circle["state"] == "closed" and circle["update_id"] == closed["update_id"]
    # the page turned the drag into the world circle the test aimed at (within a pixel or two)
    assert abs(circle["x"] - mx) <= 2 * box.m_per_px and abs(circle["y"] - my) <= 2 * box.m_per_px
    assert abs(circle["r"] - CLOSURE_M) <= 2 * box.m_per_px
    around = haul_of(page, task_id, newer_than=haul["revision"])
    assert around["route_id"] == haul["route_id"]
    assert min_distance(around["points"], circle["x"], circle["y"]) > 0.9 * circle["r"], \
        "the new revision still crosses the closure"
    # the map follows: the new terrain picture, and the closure drawn in red at its centre
    page.wait_for_function(
        "v => { const img = document.getElementById('terrain'); return img.dataset.version === v"
        " && img.complete && img.naturalWidth > 0 && window.__dash.snap.terrain.version === v; }",
        arg=closed["version"], timeout=WAIT_MS)
    cx, cy = box.screen(circle["x"], circle["y"])
    red, green, _, alpha = page.evaluate(
        """([x, y]) => { const c = document.getElementById('map'), b = c.getBoundingClientRect();
        const k = c.width / b.width; return [...c.getContext('2d').getImageData(
        Math.round((x - b.left) * k), Math.round((y - b.top) * k), 1, 1).data]; }""",
        [cx, cy])
    assert alpha > 0 and red > green, "no closure painted at the circle's centre"
    assert page.locator("#closures .closure").count() == 1
    history = oracle.terrain_history().entries
    assert history[-1].update.update_id == closed["update_id"]
    assert history[-1].version_after == closed["version"]
    page.screenshot(path=str(artifact_dir / "dashboard_console_closed.png"))

    # reopened with its button: the dispatcher's terrain is the site's own again
    since = log_length(page)
    page.click("#closures button.reopen")
    reopened = said(page, since, "reopen", True, "reopened #")
    assert reopened["version"] == dash_site.terrain.version
    assert page.evaluate("() => window.__dash.console.closures.length") == 0
    assert page.locator("#closures").inner_text() == "none made here"
    assert oracle.terrain_history().entries[-1].version_after == dash_site.terrain.version

    # cancelled with its row's button: the row says failed / cancelled, so does the dispatcher
    since = log_length(page)
    page.click(f"#tasks button.cancel[data-task='{task_id}']")
    said(page, since, "cancel", True, f"task {task_id} cancelled, now failed")
    page.wait_for_function(
        "id => { const row = document.querySelector(`#tasks tr[data-task='${id}']`);"
        " return row && row.cells[1].textContent === 'failed'"
        " && row.cells[5].textContent === 'cancelled'; }", arg=task_id, timeout=WAIT_MS)
    final = oracle.status(task_id)
    assert final.status == "failed" and final.error is not None
    assert final.error.code == "cancelled" and "alice" in final.error.message
    assert page.page_errors == []


def test_a_viewer_is_refused_in_words_and_nothing_changes(
        page: Any, console: Console, dash_site: Site) -> None:
    oracle = console.oracle
    watched = oracle.submit(HaulTask(task_id="viewer-watch", origin=Point(location="shovel-2"),
                                     destination=Point(location="dump-1"), truck_id="truck-2"))
    assert watched.status != "failed", watched
    page.goto(console.dashboard.url)
    # with a credentials file the live view waits for a login (test_dashboard_login.py)
    page.wait_for_function("() => window.__dash.console && window.__dash.console.api === true"
                           " && window.__dash.locked === true", timeout=WAIT_MS)
    since = log_length(page)
    log_in(page, "bob", PASSWORD)
    said(page, since, "log in", True, "logged in as bob (viewer)")
    page.wait_for_function("() => window.__dash.snap", timeout=WAIT_MS)
    assert page.locator("#whoami").inner_text() == "bob · viewer (reads only)"
    page.wait_for_function("() => document.querySelector(\"#tasks button.cancel"
                           "[data-task='viewer-watch']\")", timeout=WAIT_MS)
    tasks_before = {t.task_id: t.status for t in oracle.tasks(limit=5000)}
    edits_before = len(oracle.terrain_history().entries)

    since = submit_task(page, "shovel-1", "crusher", "truck-1")
    said(page, since, "new task", False, VIEWER_REFUSAL)
    box = map_box(page)
    since = log_length(page)
    x, y = dash_site.terrain.world(*dash_site.terrain.locations["shovel-3"])[:2]
    drag_circle(page, box, x + 60, y + 60, 20)
    said(page, since, "close", False, VIEWER_REFUSAL)
    assert page.evaluate("() => window.__dash.console.closures.length") == 0
    since = log_length(page)
    page.click("#tasks button.cancel[data-task='viewer-watch']")
    said(page, since, "cancel", False, "task viewer-watch: " + VIEWER_REFUSAL)
    since = log_length(page)
    page.click("#logout")
    said(page, since, "log out", True, "bob logged out")
    page.wait_for_function("() => document.getElementById('whoami').textContent"
                           ".startsWith('not logged in')", timeout=WAIT_MS)

    # the dispatcher's own word: no task more, none cancelled, no terrain edit
    tasks_after = {t.task_id: t.status for t in oracle.tasks(limit=5000)}
    assert set(tasks_after) == set(tasks_before)
    assert tasks_after["viewer-watch"] != "failed"
    assert oracle.status("viewer-watch").status == tasks_before["viewer-watch"]
    assert len(oracle.terrain_history().entries) == edits_before
    assert page.page_errors == []


@pytest.mark.parametrize("api", [True, False], ids=["no-credentials", "no-api"])
def test_a_read_only_dashboard_says_why_its_controls_do_nothing(
        page: Any, dash_site: Site, api: bool) -> None:
    refusal = ("the dashboard runs without a credentials file: actions are off" if api else
               "this dashboard has no console API: it is read-only")
    who = ("anonymous viewer: no credentials file, so actions are off" if api else
           "no console on this dashboard: it is read-only")
    with in_process(dash_site) as bus:
        net: Any = bus
        dash = Dashboard(net.connect(), KEYS, dash_site, port=0, push_s=0.1, api=api)
        oracle = ConsoleClient(net.connect(), KEYS, timeout_s=WAIT_S)
        try:
            page.goto(dash.url)
            page.wait_for_function("() => window.__dash.console && window.__dash.console.api"
                                   " !== null && window.__dash.snap", timeout=WAIT_MS)
            assert page.locator("#whoami").inner_text() == who
            assert page.locator("#login-form").is_hidden()
            assert page.locator("#logout").is_hidden()
            since = submit_task(page, "shovel-1", "crusher", "")
            said(page, since, "new task", False, refusal)
            since = log_length(page)
            x, y = dash_site.terrain.world(*dash_site.terrain.locations["shovel-3"])[:2]
            drag_circle(page, map_box(page), x + 60, y + 60, 20)
            said(page, since, "close", False, refusal)
            assert oracle.tasks(limit=5000) == []
            assert len(oracle.terrain_history().entries) == 0
            assert page.page_errors == []
        finally:
            page.context.close()  # ends the SSE stream before the server stops
            dash.close()
