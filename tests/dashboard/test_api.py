"""The HTTP API (``/api/v1``) on a real uvicorn over a real dispatcher on the in-memory bus.

The dispatcher is ``dispatcher.server.in_process`` on the demo site; the
dashboard serves on 127.0.0.1 (port 0) with a credentials file made here:
an operator and a viewer token, an operator user with a password. Each test
checks what the API answers and, for refusals, that nothing changed, by
asking the dispatcher itself over the bus (an independent client session).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from dispatcher.client import ConsoleClient
from dispatcher.credentials import load_credentials, new_token, password_entry
from dispatcher.dashboard import Dashboard
from dispatcher.dashboard.api import MAX_BODY, SESSION_COOKIE
from dispatcher.protocol import Keys, Route, TaskStatus
from dispatcher.server import in_process
from dispatcher.site import Site, builtin_site

KEYS = Keys("mine", "demo")
TIMEOUT = 60.0
PASSWORD = "open sesame 42"


@pytest.fixture(scope="module")
def site() -> Site:
    return builtin_site("demo")


@pytest.fixture(scope="module")
def tokens(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    op_token, op_entry = new_token("mes", "operator")
    view_token, view_entry = new_token("wall-screen", "viewer")
    path = tmp_path_factory.mktemp("creds") / "credentials.toml"
    path.write_text(op_entry + view_entry + password_entry("alice", "operator", PASSWORD)
                    + password_entry("bob", "viewer", PASSWORD))
    return {"operator": op_token, "viewer": view_token, "path": path}


@pytest.fixture(scope="module")
def served(site: Site, tokens: dict[str, Any]) -> Iterator[tuple[str, ConsoleClient]]:
    with in_process(site) as bus:
        assert hasattr(bus, "connect")
        dash = Dashboard(bus.connect(), KEYS, site, port=0, push_s=0.05,  # type: ignore[attr-defined]
                         credentials=load_credentials(tokens["path"]))
        oracle = ConsoleClient(bus.connect(), KEYS, timeout_s=TIMEOUT)  # type: ignore[attr-defined]
        try:
            yield dash.url.rstrip("/"), oracle
        finally:
            dash.close()


@pytest.fixture
def http(served: tuple[str, ConsoleClient]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=served[0], timeout=TIMEOUT) as client:
        yield client


def bearer(tokens: dict[str, Any], role: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {tokens[role]}"}


def task_ids(oracle: ConsoleClient) -> set[str]:
    return {t.task_id for t in oracle.tasks(limit=5000)}


def test_the_schema_describes_every_operation(http: httpx.Client) -> None:
    schema = http.get("/openapi.json").json()
    assert schema["servers"] == [{"url": "/api/v1"}]
    assert {p: sorted(ops) for p, ops in schema["paths"].items()} == {
        "/tasks": ["get", "post"], "/tasks/{task_id}": ["get"],
        "/tasks/{task_id}/cancel": ["post"], "/trucks": ["get"], "/routes": ["post"],
        "/terrain/edits": ["post"], "/terrain/history": ["get"],
        "/session": ["delete", "get", "post"]}
    assert "TaskStatus" in schema["components"]["schemas"]


def test_an_operator_token_submits_follows_and_cancels_a_task(
        http: httpx.Client, tokens: dict[str, Any], served: tuple[str, ConsoleClient]) -> None:
    op = bearer(tokens, "operator")
    got = http.post("/api/v1/tasks", headers=op, json={
        "task_id": "api-1", "origin": {"location": "shovel-1"},
        "destination": {"location": "crusher"}, "truck_id": "truck-1"})
    assert got.status_code == 201, got.text
    first = TaskStatus.model_validate(got.json())
    assert first.task_id == "api-1" and first.status in ("accepted", "planned", "assigned")
    status = http.get("/api/v1/tasks/api-1", headers=op).json()
    assert status["task_id"] == "api-1"
    assert "api-1" in [t["task_id"] for t in http.get("/api/v1/tasks", headers=op).json()]
    cancelled = http.post("/api/v1/tasks/api-1/cancel", headers=op, json={"reason": "test"})
    assert cancelled.status_code == 200, cancelled.text
    assert (cancelled.json()["status"], cancelled.json()["error"]["code"]) == (
        "failed", "cancelled")
    assert served[1].status("api-1").status == "failed"  # the dispatcher's own word
    again = http.post("/api/v1/tasks/api-1/cancel", headers=op)
    assert again.status_code == 409 and again.json()["code"] == "conflict"
    missing = http.get("/api/v1/tasks/nope", headers=op)
    assert missing.status_code == 404 and missing.json()["code"] == "unknown_task"
    bad = http.post("/api/v1/tasks", headers=op, json={
        "origin": {"location": "nowhere"}, "destination": {"location": "crusher"}})
    assert bad.status_code == 422 and bad.json()["code"] == "unknown_location"


def test_a_viewer_reads_and_is_refused_every_action_which_changes_nothing(
        http: httpx.Client, tokens: dict[str, Any], served: tuple[str, ConsoleClient]) -> None:
    view = bearer(tokens, "viewer")
    assert http.get("/api/v1/trucks", headers=view).status_code == 200
    route = http.post("/api/v1/routes", headers=view, json={
        "request_id": "v1", "start": {"location": "park"}, "goal": {"location": "crusher"}})
    assert route.status_code == 200, route.text
    assert Route.model_validate(route.json()).request_id == "v1"
    before = task_ids(served[1])
    history = len(served[1].terrain_history().entries)
    for path, body in [
            ("/api/v1/tasks", {"task_id": "v-1", "origin": {"location": "shovel-1"},
                               "destination": {"location": "crusher"}}),
            ("/api/v1/tasks/api-1/cancel", {}),
            ("/api/v1/terrain/edits", {"action": "close",
                                       "circle": {"x": 400, "y": 400, "r": 10}})]:
        got = http.post(path, headers=view, json=body)
        assert got.status_code == 403 and got.json()["code"] == "forbidden", (path, got.text)
        assert "viewer" in got.json()["message"]
    assert task_ids(served[1]) == before
    assert len(served[1].terrain_history().entries) == history


def test_without_valid_credentials_nothing_is_answered_but_401(http: httpx.Client) -> None:
    for headers in ({}, {"Authorization": "Bearer not-a-token"},
                    {"Authorization": "Basic YWxpY2U6c2VzYW1l"}, {"Authorization": "Bearer"}):
        for method, path in (("GET", "/api/v1/trucks"), ("POST", "/api/v1/tasks")):
            got = http.request(method, path, headers=headers, json={})
            assert got.status_code == 401, (headers, path, got.text)
            assert got.json()["code"] == "unauthorized"
            assert "not-a-token" not in got.text  # a secret is never echoed


def test_login_sets_a_session_whose_actions_need_the_csrf_token(
        served: tuple[str, ConsoleClient]) -> None:
    with httpx.Client(base_url=served[0], timeout=TIMEOUT) as browser:
        wrong = browser.post("/api/v1/session", json={"name": "alice", "password": "nope!"})
        assert wrong.status_code == 401 and SESSION_COOKIE not in browser.cookies
        ok = browser.post("/api/v1/session", json={"name": "alice", "password": PASSWORD})
        assert ok.status_code == 200, ok.text
        csrf = ok.json()["csrf_token"]
        cookie = ok.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie
        assert browser.get("/api/v1/session").json()["name"] == "alice"
        task = {"task_id": "s-1", "origin": {"location": "shovel-2"},
                "destination": {"location": "dump-1"}, "truck_id": "truck-2"}
        forged = browser.post("/api/v1/tasks", json=task)  # a cross-site post has no token
        assert forged.status_code == 403 and "CSRF" in forged.json()["message"]
        form = browser.post("/api/v1/tasks", data={"task_id": "s-1"})  # an HTML form post
        assert form.status_code in (400, 403) and form.json()["code"] in ("bad_request",
                                                                          "forbidden")
        assert "s-1" not in task_ids(served[1])
        done = browser.post("/api/v1/tasks", json=task, headers={"X-CSRF-Token": csrf})
        assert done.status_code == 201, done.text
        out = browser.delete("/api/v1/session", headers={"X-CSRF-Token": csrf})
        assert out.status_code == 204
        assert browser.get("/api/v1/trucks").status_code == 401  # logged out


def test_a_viewer_login_cannot_act(served: tuple[str, ConsoleClient]) -> None:
    with httpx.Client(base_url=served[0], timeout=TIMEOUT) as browser:
        csrf = browser.post("/api/v1/session", json={"name": "bob",
                                                     "password": PASSWORD}).json()["csrf_token"]
        got = browser.post("/api/v1/tasks/api-1/cancel", headers={"X-CSRF-Token": csrf})
        assert got.status_code == 403 and got.json()["code"] == "forbidden"


def test_terrain_edits_over_http_say_who_was_rerouted(
        http: httpx.Client, tokens: dict[str, Any], site: Site) -> None:
    op = bearer(tokens, "operator")
    x, y, _ = site.terrain.world(*site.terrain.locations["park"])
    got = http.post("/api/v1/terrain/edits", headers=op, json={
        "action": "raise", "circle": {"x": x + 40, "y": y + 40, "r": 8}, "by_m": 0.5,
        "update_id": "api-raise"})
    assert got.status_code == 200, got.text
    (outcome,) = got.json()["outcomes"]
    assert outcome["outcome"] == "applied" and outcome["changed_cells"] > 0
    history = http.get("/api/v1/terrain/history", headers=op).json()
    assert history["entries"][-1]["update"]["update_id"] == "api-raise"
    for body, field in [({"action": "raise", "circle": {"x": 1, "y": 1, "r": 5}}, "by_m"),
                        ({"action": "close"}, "circle"),
                        ({"action": "close", "polygon": [[1, 1], [2, 2]]}, "polygon"),
                        ({"action": "explode", "circle": {"x": 1, "y": 1, "r": 5}}, "action")]:
        bad = http.post("/api/v1/terrain/edits", headers=op, json=body)
        assert bad.status_code == 400 and bad.json()["code"] == "bad_request", bad.text
        assert field in (bad.json().get("field") or "") + bad.json()["message"]
    off = http.post("/api/v1/terrain/edits", headers=op, json={
        "action": "close", "circle": {"x": -9000, "y": -9000, "r": 5}})
    assert off.status_code == 422 and off.json()["code"] == "out_of_bounds"


@pytest.mark.parametrize(("method", "path", "kwargs", "status"), [
    ("POST", "/api/v1/tasks", {"content": b"{not json"}, 400),
    ("POST", "/api/v1/tasks", {"content": b"[1, 2]"}, 400),
    ("POST", "/api/v1/tasks", {"json": {"origin": {"location": "a"}, "destination": {
        "location": "b"}, "priority": 101}}, 400),
    ("POST", "/api/v1/tasks", {"json": {"origin": {"location": "a"}, "destination": {
        "location": "b"}, "extra": 1}}, 400),
    ("POST", "/api/v1/tasks", {"content": b"x" * (MAX_BODY + 1)}, 413),
    ("PUT", "/api/v1/tasks", {}, 405),
    ("DELETE", "/api/v1/trucks", {}, 405),
    ("GET", "/api/v1/nothing-here", {}, 404),
    ("GET", "/api/v1/tasks/..%2F..%2Fetc%2Fpasswd", {}, 404),
    ("GET", "/api/v1/tasks/" + "a" * 200, {}, 400),
    ("GET", "/api/v1/tasks?limit=0", {}, 400),
    ("GET", "/api/v1/tasks?status=lost", {}, 400),
])
def test_bad_requests_get_codes_never_a_500(http: httpx.Client, tokens: dict[str, Any],
                                            method: str, path: str, kwargs: dict[str, Any],
                                            status: int) -> None:
    headers = {**bearer(tokens, "operator"), "Content-Type": "application/json"}
    got = http.request(method, path, headers=headers, **kwargs)
    assert got.status_code == status, got.text
    body = got.json()
    assert set(body) <= {"code", "message", "field"} and body["message"]
    assert "Traceback" not in got.text


def test_without_a_credentials_file_reads_work_and_actions_are_off(site: Site) -> None:
    with in_process(site) as bus:
        dash = Dashboard(bus.connect(), KEYS, site, port=0)  # type: ignore[attr-defined]
        try:
            with httpx.Client(base_url=dash.url.rstrip("/"), timeout=TIMEOUT) as http:
                assert http.get("/api/v1/trucks").status_code == 200
                got = http.post("/api/v1/tasks", json={
                    "task_id": "anon", "origin": {"location": "shovel-1"},
                    "destination": {"location": "crusher"}})
                assert got.status_code == 403 and "credentials" in got.json()["message"]
                assert http.post("/api/v1/session", json={
                    "name": "alice", "password": PASSWORD}).status_code == 401
        finally:
            dash.close()


def test_a_credentials_file_with_mistakes_is_refused_naming_the_entry(tmp_path: Path) -> None:
    from dispatcher.credentials import CredentialsError

    _, entry = new_token("mes", "operator")
    for text, message in [
            ("", "no [[users]] or [[tokens]]"),
            ("[[users]]\nname = 'a'\nrole = 'admin'\npassword = 'x'\n", "users[0]: role"),
            ("[[users]]\nname = 'a'\nrole = 'viewer'\npassword = 'plain'\n",
             "users[0]: password must be"),
            ("[[tokens]]\nname = 'a'\nrole = 'viewer'\nsha256 = 'abc'\n", "tokens[0]: sha256"),
            (entry + "[[tokens]]\nname = 'b'\nrole = 'viewer'\nsecret = 'x'\n",
             "tokens[1]: unknown key(s) secret"),
            ("[admins]\n", "unknown table(s) admins")]:
        path = tmp_path / "c.toml"
        path.write_text(text)
        with pytest.raises(CredentialsError) as info:
            load_credentials(path)
        assert message in str(info.value)
        assert "plain" not in str(info.value)  # no secret in the message


def test_the_credentials_commands_make_entries_the_file_accepts(tmp_path: Path) -> None:
    import subprocess
    import sys

    def cli(*args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "dispatcher.cli", *args], input=stdin,
                              capture_output=True, text=True, timeout=TIMEOUT, check=False)

    token = cli("credentials", "token", "mes", "--role", "operator")
    user = cli("credentials", "user", "carol", "--role", "viewer", stdin="long enough pw\n")
    assert token.returncode == 0 and user.returncode == 0, (token.stderr, user.stderr)
    secret = token.stderr.rsplit(": ", 1)[-1].strip()
    assert secret not in token.stdout and "long enough pw" not in user.stdout  # no secret kept
    path = tmp_path / "credentials.toml"
    path.write_text(token.stdout + user.stdout)
    creds = load_credentials(path)
    assert creds.token(secret) is not None and creds.token(secret).role == "operator"  # type: ignore[union-attr]
    assert creds.login("carol", "long enough pw") is not None
    assert creds.login("carol", "wrong") is None and creds.login("nobody", "x") is None
    short = cli("credentials", "user", "dave", "--role", "viewer", stdin="short\n")
    assert short.returncode == 1 and "error [bad_request]" in short.stderr
    (tmp_path / "bad.toml").write_text("[[users]]\nname = 1\n")
    dash = cli("dashboard", "--credentials", str(tmp_path / "bad.toml"), "--port", "0")
    assert dash.returncode == 1 and "error [bad_request]: credentials file" in dash.stderr
    assert dash.stderr.count("\n") == 1


def test_a_fuzz_of_bodies_paths_and_headers_never_gets_a_500(
        http: httpx.Client, tokens: dict[str, Any]) -> None:
    """Random JSON bodies on every POST route, random path segments and header values:
    every answer is a code and an Error body, never a 500 or a traceback."""
    from urllib.parse import quote

    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    json_values = st.recursive(
        st.none() | st.booleans() | st.integers()
        | st.floats(allow_nan=False, allow_infinity=False)  # JSON carries neither
        | st.text(max_size=20),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8),
                                                                    inner, max_size=4),
        max_leaves=10)
    posts = st.sampled_from(["/api/v1/tasks", "/api/v1/tasks/x/cancel", "/api/v1/routes",
                             "/api/v1/terrain/edits", "/api/v1/session"])
    op = bearer(tokens, "operator")

    @settings(max_examples=40, deadline=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(path=posts, body=json_values, segment=st.text(min_size=1, max_size=30),
           header=st.text(max_size=40).filter(  # what HTTP can carry in a header value
               lambda h: h.isprintable() and h.isascii() and h == h.strip()))
    def probe(path: str, body: Any, segment: str, header: str) -> None:
        for got in (http.post(path, headers=op, json=body),
                    http.get(f"/api/v1/tasks/{quote(segment, safe='')}", headers=op),
                    http.get("/api/v1/trucks", headers={"Authorization": header})):
            assert got.status_code < 500 or got.status_code in (503, 504), got.text
            assert "Traceback" not in got.text
            if got.headers.get("content-type", "").startswith("application/json") and \
                    got.status_code >= 400:
                assert {"code", "message"} <= set(got.json())

    probe()
