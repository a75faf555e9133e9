"""The site files in ``deploy/zenoh/`` at work: ``serve`` as a TLS router with client
certificates and access control, clients over ``--zenoh-config``.

The certificates are made by the shipped ``deploy/zenoh/make-certs.sh`` (openssl),
once for the module; the shipped ``router.json5`` and ``client.json5`` are used as
they are, with ``/etc/pitdispatch/certs/`` pointed at the test's directory. Every
session is on 127.0.0.1 (``tls/127.0.0.1:<port>``, the router certificate lists
that address) with multicast scouting off.

Oracles: a route is ``planner.answer.answer`` on the same site (its terrain with the
roads applied, its planner defaults: a drivable polyline), without distance fields;
"denied" is shown by an observer with a dispatcher certificate that gets the sender's
next, allowed message but not the denied one sent just before it (one session's
messages reach the router in order).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from cli_child import CliProcess

from dispatcher.protocol import (
    HaulTask,
    Header,
    Keys,
    Point,
    Route,
    RouteRequest,
    TruckState,
    decode,
    encode,
)
from dispatcher.site import builtin_site
from dispatcher.transport.zenoh_bus import ZenohBus, client_config
from planner.answer import answer
from planner.fields import FieldSet

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
CERT_DIR = "/etc/pitdispatch/certs/"
KEYS = Keys("mine", "demo")
START_S = 60.0
WAIT_S = 10.0
GET_S = 10.0
IDENTITIES = ("dispatcher-1", "dispatcher-2", "truck-1", "operator", "dashboard")

if shutil.which("openssl") is None and not os.environ.get("CI"):
    pytest.skip("openssl is needed to make the certificates", allow_module_level=True)


def installed(text: str, certs: Path, cn: str | None = None) -> str:
    """A deploy file's text with its certificate paths in ``certs`` (``cn``'s client pair)."""
    if cn is not None:
        text = text.replace(f"{CERT_DIR}client.", f"{certs}/{cn}.")
    return text.replace(CERT_DIR, f"{certs}/")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(d), "localhost,127.0.0.1",
                    *IDENTITIES], check=True, capture_output=True, timeout=60)
    return d


@pytest.fixture(scope="module")
def client_file(certs: Path) -> Callable[[str], Path]:
    """``client.json5`` installed for one identity (a file per CN)."""
    text = (DEPLOY / "client.json5").read_text()

    def make(cn: str) -> Path:
        path = certs / f"client-{cn}.json5"
        path.write_text(installed(text, certs, cn))
        return path

    return make


@pytest.fixture(scope="module")
def router(certs: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``pitdispatch serve`` as the site router: the shipped router.json5, TLS on loopback."""
    tmp = tmp_path_factory.mktemp("mtls-serve")
    config = tmp / "router.json5"
    config.write_text(installed((DEPLOY / "router.json5").read_text(), certs))
    for attempt in range(3):  # a picked port can be taken before serve listens on it
        endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        sp = CliProcess(["serve", "--listen", endpoint, "--zenoh-config", str(config),
                         "--workers", "0"], tmp / f"serve-{attempt}.stderr")
        if sp.wait_line("serving", START_S) is not None:
            break
        sp.stop(timeout=5.0)
    else:
        raise RuntimeError(f"serve over TLS did not start: {sp.lines}\n{sp.stderr()}")
    try:
        yield endpoint
    finally:
        assert sp.stop() == 0, sp.stderr()


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def session(router: str, client_file: Callable[[str], Path]) -> Iterator[Callable[[str],
                                                                                   ZenohBus]]:
    """Client buses over mTLS by identity; closed after the test."""
    buses: list[ZenohBus] = []

    def make(cn: str) -> ZenohBus:
        bus = ZenohBus(client_config([router]), base_file=client_file(cn))
        buses.append(bus)
        return bus

    yield make
    for b in buses:
        b.close()


class Seen:
    """Keys an observer session got, with an event per key."""

    def __init__(self, bus: ZenohBus, *key_exprs: str) -> None:
        self.keys: list[str] = []
        self._cond = threading.Condition()
        for k in key_exprs:
            bus.subscribe(k, self._on)

    def _on(self, key: str, _payload: bytes) -> None:
        with self._cond:
            self.keys.append(key)
            self._cond.notify_all()

    def wait(self, key: str, timeout_s: float = WAIT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key in self.keys, timeout_s)

    def settle(self, sender: ZenohBus, key: str) -> None:
        """``sender`` puts on an allowed ``key`` until it arrives: the routes are in place."""
        for _ in range(50):
            sender.put(key, b"{}")
            if self.wait(key, 0.1):
                return
        pytest.fail(f"the observer never got {key}")


def request(rid: str) -> bytes:
    return encode(RouteRequest(request_id=rid, start=Point(location="shovel-1"),
                               goal=Point(location="crusher")))


def test_a_truck_with_its_certificate_gets_the_planners_route(
        session: Callable[[str], ZenohBus]) -> None:
    site = builtin_site("demo")
    replies = session("truck-1").get(KEYS.plan(), request("mtls-1"), timeout_s=GET_S)
    assert len(replies) == 1 and replies[0].ok, replies
    route = decode(Route, replies[0].payload)
    oracle = answer(site.terrain, "shovel-1", "crusher", site.profile("loaded"),
                    site.planner.options(), fields=FieldSet(site.terrain.version))
    assert route.cost == pytest.approx(oracle.cost, rel=1e-12)
    assert len(route.waypoints) == len(oracle.waypoints)
    assert [v for w in route.waypoints for v in w] == pytest.approx(
        [v for w in oracle.waypoints for v in w], rel=1e-12)
    assert route.drivable == (True if oracle.drivable else None)


def test_clients_without_a_certificate_of_the_site_ca_are_refused(
        router: str, certs: Path, tmp_path: Path) -> None:
    no_cert = tmp_path / "no-cert.json5"
    no_cert.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(certs / "ca.pem")}}}}))
    other = tmp_path / "other-ca"
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(other), "localhost",
                    "truck-1"], check=True, capture_output=True, timeout=60)
    foreign = tmp_path / "foreign.json5"
    foreign.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
        "connect_certificate": str(other / "truck-1.pem"),
        "connect_private_key": str(other / "truck-1.key")}}}}))
    plain = router.replace("tls/", "tcp/")
    for config, endpoint in ((no_cert, router), (foreign, router), (None, plain)):
        with pytest.raises(ConnectionError, match="cannot reach the Zenoh router at") as e:
            ZenohBus(client_config([endpoint]), base_file=config)
        assert endpoint in str(e.value) and ".rs:" not in str(e.value)


def test_a_truck_cannot_forge_routes_or_answer_route_requests(
        session: Callable[[str], ZenohBus]) -> None:
    observer, truck, operator = session("dispatcher-2"), session("truck-1"), session("operator")
    seen = Seen(observer, KEYS.truck_route("truck-2"), KEYS.truck_state("truck-1"),
                KEYS.task_status("forged"))
    state = TruckState(header=Header(sender="truck-1", seq=1, stamp=datetime.now(UTC)),
                       truck_id="truck-1", x=10.0, y=20.0, status="idle")
    seen.settle(truck, KEYS.truck_state("truck-1"))
    seen.keys.clear()

    truck.put(KEYS.truck_route("truck-2"), b"{}")  # denied: only a dispatcher publishes routes
    truck.put(KEYS.task_status("forged"), b"{}")  # denied: task status too
    truck.put(KEYS.truck_state("truck-1"), encode(state))  # allowed, after them
    assert seen.wait(KEYS.truck_state("truck-1"))
    assert seen.keys == [KEYS.truck_state("truck-1")]

    fake: list[Any] = []
    truck.queryable(KEYS.plan(), fake.append)  # denied: a truck posing as the dispatcher
    truck.put(KEYS.truck_state("truck-1"), encode(state))  # allowed, after the declaration
    assert seen.wait(KEYS.truck_state("truck-1"))  # ... so the router has seen both
    replies = operator.get(KEYS.plan(), request("mtls-2"), timeout_s=GET_S)
    assert [r.ok for r in replies] == [True], replies
    assert decode(Route, replies[0].payload).request_id == "mtls-2"
    assert fake == []


def test_a_dashboard_only_listens_and_an_operator_puts_tasks(
        session: Callable[[str], ZenohBus]) -> None:
    observer, dashboard, operator = (session("dispatcher-2"), session("dashboard"),
                                     session("operator"))
    seen = Seen(observer, KEYS.tasks_all())
    probe = f"{KEYS.root}/query/probe"  # a read query a dashboard may ask
    asked: list[str] = []
    observer.queryable(probe, lambda q: (asked.append(q.key), q.reply(q.key, b"{}")))
    for _ in range(50):
        if any(r.ok for r in dashboard.get(probe, b"", timeout_s=1.0)):
            break
    else:
        pytest.fail("the dashboard's read query never got through")
    seen.settle(operator, KEYS.task("t-op-0"))
    task = HaulTask(task_id="t-dash", origin=Point(location="shovel-1"),
                    destination=Point(location="crusher"), truck_id="truck-1")
    asked.clear()
    dashboard.put(KEYS.task("t-dash"), encode(task))  # denied
    assert any(r.ok for r in dashboard.get(probe, b"", timeout_s=GET_S))  # allowed, after it
    assert asked == [probe]
    operator.put(KEYS.task("t-op"), encode(task.model_copy(update={"task_id": "t-op"})))
    assert seen.wait(KEYS.task("t-op"))
    assert KEYS.task("t-dash") not in seen.keys


def test_the_dashboard_cli_connects_over_mtls(
        router: str, client_file: Callable[[str], Path], tmp_path: Path,
        cli_process: Callable[..., CliProcess]) -> None:
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}/"
    dash = cli_process(["dashboard", "--connect", router, "--zenoh-config",
                        str(client_file("dashboard")), "--port", str(port)],
                       tmp_path / "dash.stderr")
    assert dash.wait_line("dashboard at", START_S), (dash.lines, dash.stderr())
    body: dict[str, Any] = {}
    for _ in range(100):  # the dispatcher's 1 Hz metrics, over the TLS session
        body = httpx.get(url + "api/state", timeout=5).json()
        if body["dispatchers"]:
            break
        time.sleep(0.1)  # polling an HTTP endpoint: there is no event to wait on
    assert [d["dispatcher_id"] for d in body["dispatchers"]] == ["dispatcher-1"], body
    assert dash.stop() == 0, dash.stderr()
