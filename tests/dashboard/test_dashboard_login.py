"""With a credentials file the whole live view is behind the login, not only the API's actions.

A real dashboard (127.0.0.1, port 0) over a real dispatcher (``in_process``,
demo site) on the in-memory bus, read with httpx: ``/events``, ``/api/state``
and ``/terrain.png`` answer 401 (the API's error body) without a session
cookie or a bearer token, 200 with either, of any role; ``/``, ``/static`` and
``/healthz`` stay open; a logout ends the stream it opened. Without a
credentials file everything is open, as before. In a real Chromium
(``browser``): the page shows the login and no site, a viewer's login brings
the trucks and the map, a logout the login again.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from dash_helpers import Fleet, wait_until

from dispatcher.credentials import load_credentials, new_token, password_entry
from dispatcher.dashboard import Dashboard
from dispatcher.dashboard.api import SESSION_COOKIE
from dispatcher.protocol import Keys
from dispatcher.server import in_process
from dispatcher.site import Site, builtin_site

KEYS = Keys("mine", "demo")
TIMEOUT = 60.0
WAIT_MS = 60_000
PASSWORD = "open sesame 42"
LIVE = ("/events", "/api/state", "/terrain.png")
OPEN = ("/", "/healthz", "/static/dashboard.js", "/static/console.js")


@pytest.fixture(scope="module")
def site() -> Site:
    return builtin_site("demo")


@dataclass
class Locked:
    dashboard: Dashboard
    tokens: dict[str, str]  # role -> a bearer token of it

    @property
    def url(self) -> str:
        return self.dashboard.url.rstrip("/")


@pytest.fixture(scope="module")
def locked(site: Site, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Locked]:
    op_token, op_entry = new_token("mes", "operator")
    view_token, view_entry = new_token("wall-screen", "viewer")
    path = tmp_path_factory.mktemp("login-creds") / "credentials.toml"
    path.write_text(op_entry + view_entry + password_entry("alice", "operator", PASSWORD)
                    + password_entry("bob", "viewer", PASSWORD))
    with in_process(site) as bus:
        net: Any = bus  # an InMemoryBus session: connect() gives more on the same network
        dash = Dashboard(net.connect(), KEYS, site, port=0, push_s=0.05,
                         credentials=load_credentials(path))
        fleet = Fleet(net.connect(), KEYS, site)
        try:
            fleet.online("truck-1", "park")
            fleet.online("truck-2", "crusher")
            yield Locked(dash, {"operator": op_token, "viewer": view_token})
        finally:
            fleet.close()
            dash.close()


def first_event(http: httpx.Client, **kwargs: Any) -> tuple[int, str | None]:
    """The status of ``GET /events`` and, for a 200, the name of its first event."""
    with http.stream("GET", "/events", **kwargs) as resp:
        if resp.status_code != 200:
            resp.read()
            return resp.status_code, None
        assert resp.headers["content-type"].startswith("text/event-stream")
        for line in resp.iter_lines():
            if line.startswith("event:"):
                return 200, line[6:].strip()
    raise AssertionError("the stream ended before its first event")


def assert_live_view(http: httpx.Client, **kwargs: Any) -> None:
    """``/events``, ``/api/state`` and ``/terrain.png`` answer, with what the page needs."""
    assert first_event(http, **kwargs) == (200, "state")
    state = http.get("/api/state", **kwargs)
    assert state.status_code == 200, state.text
    assert {"trucks", "history", "routes", "terrain"} <= set(state.json())
    png = http.get("/terrain.png", **kwargs)
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG"), png.text[:200]


def log_in(http: httpx.Client, name: str) -> str:
    """Log ``name`` in on ``http`` (it keeps the cookie); the session's CSRF token."""
    got = http.post("/api/v1/session", json={"name": name, "password": PASSWORD})
    assert got.status_code == 200, got.text
    assert SESSION_COOKIE in http.cookies
    token: str = got.json()["csrf_token"]
    return token


def test_without_a_login_the_live_view_answers_401_and_the_page_stays_open(
        locked: Locked, site: Site) -> None:
    with httpx.Client(base_url=locked.url, timeout=TIMEOUT) as http:
        for path in (*LIVE, f"/terrain.png?v={site.terrain.version}"):
            for headers in ({}, {"Authorization": "Bearer not-a-token"},
                            {"Authorization": "Basic YWxpY2U6c2VzYW1l"},
                            {"Cookie": f"{SESSION_COOKIE}=a-session-nobody-made"}):
                got = http.get(path, headers=headers)
                assert got.status_code == 401, (path, headers, got.text)
                body = got.json()
                assert body["code"] == "unauthorized" and "log in" in body["message"], body
                assert got.headers["cache-control"] == "no-store"
                assert "not-a-token" not in got.text  # a secret is never echoed
        assert http.head("/api/state").status_code == 401  # the page's probe
        for path in OPEN:
            got = http.get(path)
            assert got.status_code == 200, (path, got.text[:200])
        assert http.get("/healthz").text == "ok"
        assert 'id="login-form"' in http.get("/").text  # the login is on the open page


@pytest.mark.parametrize("who", ["viewer-token", "operator-token", "viewer-login",
                                 "operator-login"])
def test_a_session_cookie_or_a_token_of_any_role_opens_the_live_view(
        locked: Locked, who: str) -> None:
    role, how = who.split("-")
    with httpx.Client(base_url=locked.url, timeout=TIMEOUT) as http:
        if how == "token":
            assert_live_view(http, headers={"Authorization": f"Bearer {locked.tokens[role]}"})
        else:
            log_in(http, {"viewer": "bob", "operator": "alice"}[role])
            assert_live_view(http)
        trucks = {t["truck_id"] for t in http.get("/api/state", headers={
            "Authorization": f"Bearer {locked.tokens[role]}"}).json()["trucks"]}
        assert {"truck-1", "truck-2"} <= trucks


def test_a_logout_ends_the_open_stream_and_its_cookie_opens_nothing_more(
        locked: Locked) -> None:
    with httpx.Client(base_url=locked.url, timeout=TIMEOUT) as http:
        csrf = log_in(http, "bob")
        sid = http.cookies[SESSION_COOKIE]
        with http.stream("GET", "/events") as stream:
            assert stream.status_code == 200
            lines = stream.iter_lines()
            assert next(line for line in lines if line.startswith("event:")) == "event: state"
            assert http.delete("/api/v1/session",
                               headers={"X-CSRF-Token": csrf}).status_code == 204
            # the server ends the stream within a push period: the rest is finite
            # (bounded by the read timeout: a stream still open would fail the test)
            for _ in lines:
                pass
        wait_until(lambda: locked.dashboard.open_streams == 0, TIMEOUT, "the stream to end")
        for path in LIVE:
            # the old cookie, sent anyway: its session is gone on the server too
            got = http.get(path, headers={"Cookie": f"{SESSION_COOKIE}={sid}"})
            assert got.status_code == 401, (path, got.text)


def test_without_credentials_everything_is_open_as_before(site: Site) -> None:
    with in_process(site) as bus:
        net: Any = bus
        dash = Dashboard(net.connect(), KEYS, site, port=0, push_s=0.05)
        try:
            with httpx.Client(base_url=dash.url.rstrip("/"), timeout=TIMEOUT) as http:
                assert_live_view(http)
                # not even a header the API would refuse closes the view
                assert_live_view(http, headers={"Authorization": "Bearer not-a-token"})
                for path in OPEN:
                    assert http.get(path).status_code == 200, path
        finally:
            dash.close()


# -- the page, in a real Chromium --------------------------------------------------------
LOCKED_PAGE = """() => { const d = window.__dash;
    return d.locked === true && d.console && d.console.api === true
      && document.getElementById('whoami').textContent.includes('log in to see the site'); }"""
LIVE_PAGE = """() => { const d = window.__dash, img = document.getElementById('terrain');
    const rows = [...document.querySelectorAll('#trucks tbody tr')].map(r => r.dataset.truck);
    const drawn = JSON.parse(document.getElementById('map').dataset.positions || '{}');
    return d.locked === false && d.connected && d.snap !== null
      && rows.includes('truck-1') && rows.includes('truck-2')
      && img.complete && img.naturalWidth > 0 && 'truck-1' in drawn && 'truck-2' in drawn; }"""
NOTHING_SHOWN = """() => { const img = document.getElementById('terrain');
    return [window.__dash.snap, window.__dash.connected,
            document.querySelectorAll('#trucks tbody tr').length,
            document.getElementById('map').dataset.positions || '{}',
            img.hasAttribute('src'), img.naturalWidth]; }"""


def assert_login_shown(page: Any) -> None:
    page.wait_for_function(LOCKED_PAGE, timeout=WAIT_MS)
    assert page.locator("#login-form").is_visible()
    assert page.locator("#logout").is_hidden()
    assert page.locator("#banner").is_visible()
    assert "log in to see the site" in page.locator("#banner").inner_text()
    assert page.evaluate(NOTHING_SHOWN) == [None, False, 0, "{}", False, 0]


@pytest.mark.browser
def test_the_page_shows_the_login_then_the_site_after_a_viewer_logs_in(
        page: Any, locked: Locked) -> None:
    page.goto(locked.dashboard.url)
    assert_login_shown(page)

    for _ in range(2):  # the view starts again on a second login, after a logout
        page.fill("#login-name", "bob")
        page.fill("#login-password", PASSWORD)
        page.click("#login")
        page.wait_for_function(LIVE_PAGE, timeout=WAIT_MS)
        assert page.locator("#whoami").inner_text() == "bob · viewer (reads only)"
        assert page.locator("#banner").get_attribute("class") != "locked"
        assert page.locator("#conn").inner_text() == "live"
        wait_until(lambda: locked.dashboard.open_streams >= 1, TIMEOUT, "the page's stream")

        page.click("#logout")
        assert_login_shown(page)
        wait_until(lambda: locked.dashboard.open_streams == 0, TIMEOUT,
                   "the page's stream to end after the logout")
    assert page.page_errors == []


@pytest.mark.browser
def test_a_logout_in_another_tab_locks_this_one_too(page: Any, locked: Locked) -> None:
    page.goto(locked.dashboard.url)
    assert_login_shown(page)
    page.fill("#login-name", "bob")
    page.fill("#login-password", PASSWORD)
    page.click("#login")
    page.wait_for_function(LIVE_PAGE, timeout=WAIT_MS)
    other = page.context.new_page()  # the same browser: the same session cookie
    errors: list[str] = []
    other.on("pageerror", lambda e: errors.append(str(e)))
    other.goto(locked.dashboard.url)
    other.wait_for_function(LIVE_PAGE, timeout=WAIT_MS)
    assert other.locator("#whoami").inner_text() == "bob · viewer (reads only)"

    other.click("#logout")
    assert_login_shown(other)
    # the server ends this page's stream with the session; the page asks why and locks
    assert_login_shown(page)
    wait_until(lambda: locked.dashboard.open_streams == 0, TIMEOUT, "both streams to end")
    assert page.page_errors == [] and errors == []
