"""``pitdispatch demo`` as an operator runs it: one command, the whole system, Ctrl-C.

The demo is started as a child process on free loopback ports (router,
metrics, dashboard), and observed only from outside, the way a user would:

- a separate Zenoh client on its router sees the trucks' states and their
  positions change (the fleet drives the dispatcher's routes), and a task
  reach ``done``;
- its Prometheus ``/metrics`` counts routes published;
- its dashboard's ``/api/state`` lists the site's trucks with positions;
- SIGINT in mid-shift stops it with status 0, and the fleet report it writes
  on the way out has tonnes == loads x payload.

Every wait is bounded (a line, an event or a predicate with a timeout).
"""

from __future__ import annotations

import json
import signal
import threading
import urllib.request
from collections.abc import Callable
from pathlib import Path

from dispatcher.protocol import Keys, TaskStatus, TruckState, decode
from dispatcher.site import builtin_site
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

START_S = 90.0  # first start compiles or loads the planner kernels
WAIT_S = 20.0
STOP_S = 60.0  # the whole demo (router, dispatcher, fleet, dashboard) winding down, busy


def test_demo_runs_router_dispatcher_fleet_and_dashboard_until_sigint(
        tmp_path: Path, free_port: Callable[[], int], cli_process: Callable[..., object]) -> None:
    router, metrics, dashboard = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router}"
    out = tmp_path / "out"
    demo = cli_process(["demo", "--listen", endpoint, "--metrics-port", str(metrics),
                        "--port", str(dashboard), "--speedup", "200", "--hours", "3",
                        "--seed", "3", "--out", str(out)], tmp_path / "demo.stderr")
    try:
        assert demo.wait_line("Ctrl-C", START_S), (demo.lines, demo.stderr())
        text = "\n".join(demo.lines)
        assert endpoint in text
        assert f"http://127.0.0.1:{metrics}/metrics" in text
        assert f"http://127.0.0.1:{dashboard}" in text

        positions: dict[str, set[tuple[float, float]]] = {}
        moved = threading.Event()

        def on_state(_key: str, payload: bytes) -> None:
            s = decode(TruckState, payload)
            seen = positions.setdefault(s.truck_id, set())
            seen.add((s.x, s.y))
            if len(seen) >= 3:
                moved.set()

        done = threading.Event()

        def on_status(_key: str, payload: bytes) -> None:
            if decode(TaskStatus, payload).status == "done":
                done.set()

        keys = Keys("mine", "demo")
        with ZenohBus(client_config([endpoint])) as bus:
            handles = [bus.subscribe(keys.truck_states_all(), on_state),
                       bus.subscribe(keys.task_status_all(), on_status)]
            assert moved.wait(WAIT_S), positions
            assert done.wait(WAIT_S), "no task done"
            for handle in handles:
                handle.close()

        with urllib.request.urlopen(f"http://127.0.0.1:{metrics}/metrics", timeout=5) as r:
            exposition = r.read().decode()
        published = [float(line.split()[-1]) for line in exposition.splitlines()
                     if line.startswith("pitdispatch_routes_published_total")]
        assert published and sum(published) > 0, exposition[:2000]

        with urllib.request.urlopen(f"http://127.0.0.1:{dashboard}/api/state", timeout=5) as r:
            state = json.load(r)
        placed = {t["truck_id"] for t in state["trucks"] if t["x"] is not None}
        assert placed == {t.truck_id for t in builtin_site("demo").fleet}, state["trucks"]
    finally:
        rc = demo.stop(timeout=STOP_S, sig=signal.SIGINT)
    assert rc == 0, (demo.lines, demo.stderr())
    assert demo.wait_line("stopped", 5.0) is not None, demo.lines
    report = json.loads((out / "report.json").read_text())
    payload_t = {t.truck_id: t.payload_t for t in builtin_site("demo").fleet}
    assert report["fleet"]["trips"] > 0, report["fleet"]
    assert report["fleet"]["tonnes"] == sum(
        row["tonnes"] for row in report["trucks"].values())
    assert all(row["tonnes"] == row["trips"] * payload_t[tid]
               for tid, row in report["trucks"].items())


def test_secure_demo_runs_over_mtls_with_access_control_and_a_login(
        tmp_path: Path, free_port: Callable[[], int], cli_process: Callable[..., object]) -> None:
    """``demo --secure``: the router speaks TLS with client certificates only, the fleet
    drives under the generated access control, and the dashboard's API needs the login
    the demo prints."""
    import re

    import httpx
    import pytest

    router, metrics, dashboard = free_port(), free_port(), free_port()
    demo = cli_process(["demo", "--secure", "--listen", f"tcp/127.0.0.1:{router}",
                        "--metrics-port", str(metrics), "--port", str(dashboard),
                        "--speedup", "200", "--hours", "3"], tmp_path / "demo.stderr")
    try:
        assert demo.wait_line("Ctrl-C", START_S), (demo.lines, demo.stderr())  # type: ignore[attr-defined]
        text = "\n".join(demo.lines)  # type: ignore[attr-defined]
        endpoint = f"tls/127.0.0.1:{router}"
        assert f"router      {endpoint}" in text and "deny by default" in text
        config = re.search(r"--zenoh-config (\S+)\)", text)
        password = re.search(r"password (\S+)\)", text)
        assert config and password, text
        with pytest.raises(ConnectionError):  # plain TCP: nobody listens for it
            ZenohBus(client_config([f"tcp/127.0.0.1:{router}"]))
        with pytest.raises(ConnectionError):  # TLS without a certificate of the site's CA
            ZenohBus(client_config([endpoint]))
        moved = threading.Event()
        positions: dict[str, set[tuple[float, float]]] = {}

        def on_state(_key: str, payload: bytes) -> None:
            s = decode(TruckState, payload)
            positions.setdefault(s.truck_id, set()).add((s.x, s.y))
            if len(positions[s.truck_id]) >= 3:
                moved.set()

        keys = Keys("mine", "demo")
        with ZenohBus(client_config([endpoint]), base_file=config.group(1)) as bus:  # a dashboard
            bus.subscribe(keys.truck_states_all(), on_state)
            assert moved.wait(WAIT_S), positions
        url = f"http://127.0.0.1:{dashboard}"
        with httpx.Client(base_url=url, timeout=WAIT_S) as http:
            assert http.get("/api/v1/trucks").status_code == 401
            login = http.post("/api/v1/session", json={"name": "operator",
                                                       "password": password.group(1)})
            assert login.status_code == 200, login.text
            trucks = http.get("/api/v1/trucks").json()
            assert {t["truck_id"] for t in trucks} == {t.truck_id for t in
                                                       builtin_site("demo").fleet}
            assert any(t.get("task_id") for t in trucks)  # the fleet works, under the ACL
    finally:
        rc = demo.stop(timeout=STOP_S, sig=signal.SIGINT)  # type: ignore[attr-defined]
    log = (tmp_path / "demo.stderr").read_text()
    assert rc == 0, log
    assert password.group(1) not in log  # printed once, on stdout; never logged
