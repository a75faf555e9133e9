"""Least privilege on the bus: the access control ``pitdispatch acl`` makes, proved denial
by denial on a real Zenoh router (a Python session in router mode on loopback).

The router authenticates clients by user and password (a dictionary file made
here) and runs the generated config (``pitdispatch acl --site demo --auth
usrpwd``, read from its output). Every session is an identity of the demo
site's roles. Each denial is checked against an observer with a dispatcher's
rights that sees the sender's *next, allowed* message: one session's messages
reach the router in order, so once that one has arrived the denied one, sent
just before, would have too. Every test runs twice: with the generated rules
(``acl``: the denial holds) and with access control off (``open``: the same
message gets through), so each test is shown to fail without the rules.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from dispatcher.protocol import Keys
from dispatcher.transport import Query
from dispatcher.transport.zenoh_bus import ZenohBus, client_config, router_config

KEYS = Keys("mine", "demo")
WAIT_S = 10.0
PASSWORDS = {name: f"pw-{name}-{i:02d}" for i, name in enumerate(
    ["dispatcher-1", "truck-1", "truck-2", "operator", "dashboard", "stranger"])}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The router config as ``pitdispatch acl`` writes it for the demo site (usrpwd)."""
    d = tmp_path_factory.mktemp("acl")
    users = d / "users.txt"
    users.write_text("".join(f"{n}:{p}\n" for n, p in PASSWORDS.items()))
    out = d / "router.json5"
    proc = subprocess.run([sys.executable, "-m", "dispatcher.cli", "acl", "--site", "demo",
                           "--auth", "usrpwd", "--users", str(users), "--out", str(out)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    return json.loads(text[text.index("{"):])  # JSON under two comment lines


@pytest.fixture(scope="module", params=["acl", "open"])
def router(request: pytest.FixtureRequest, generated: dict[str, Any]) -> Iterator[
        tuple[str, str]]:
    config = {**router_config([f"tcp/127.0.0.1:{free_port()}"]),
              "transport": generated["transport"]}
    if request.param == "acl":
        config["access_control"] = generated["access_control"]
    with ZenohBus(config) as bus:
        yield config["listen"]["endpoints"][0], request.param
        del bus


@pytest.fixture
def session(router: tuple[str, str]) -> Iterator[Callable[[str], ZenohBus]]:
    buses: list[ZenohBus] = []

    def make(name: str, password: str | None = None) -> ZenohBus:
        cfg = {**client_config([router[0]]), "transport": {"auth": {"usrpwd": {
            "user": name, "password": password or PASSWORDS[name]}}}}
        bus = ZenohBus(cfg)
        buses.append(bus)
        return bus

    yield make
    for b in buses:
        b.close()


class Observer:
    """A dispatcher-rights session that records every put and liveliness change it sees."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.keys: list[str] = []
        self.alive: list[str] = []
        self.queries: list[str] = []
        self._cond = threading.Condition()
        bus.subscribe(f"{KEYS.root}/**", self._on)
        bus.watch_alive(f"{KEYS.root}/alive/**", self._on_alive)

    def _on(self, key: str, _payload: bytes) -> None:
        with self._cond:
            self.keys.append(key)
            self._cond.notify_all()

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._cond:
            if alive:
                self.alive.append(key)
            self._cond.notify_all()

    def answer(self, key: str) -> None:
        """Declare a queryable on ``key`` that records each query it gets and answers it."""
        def on(q: Query) -> None:
            with self._cond:
                self.queries.append(q.key)
                self._cond.notify_all()
            q.reply(q.key, b"{}")
        self.bus.queryable(key, on)

    def wait_for(self, what: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(what, timeout_s)

    def settle(self, sender: ZenohBus, key: str) -> None:
        """``sender`` puts on an allowed ``key`` until it arrives: the routes are in place."""
        for _ in range(100):
            sender.put(key, b"{}")
            if self.wait_for(lambda: key in self.keys, 0.1):
                with self._cond:
                    self.keys.clear()
                return
        pytest.fail(f"the observer never got {key}")


def denied(router: tuple[str, str]) -> bool:
    return router[1] == "acl"


@pytest.fixture
def observer(session: Callable[[str], ZenohBus]) -> Observer:
    return Observer(session("dispatcher-1"))


@pytest.mark.parametrize("forged", [KEYS.truck_state("truck-2"), KEYS.truck_trip("truck-2"),
                                    KEYS.truck_route("truck-2"), KEYS.truck_route("truck-1"),
                                    KEYS.task_status("t1"), KEYS.metrics("dispatcher-1"),
                                    KEYS.task("t1"), KEYS.terrain_updates()])
def test_a_truck_speaks_only_for_itself(router: tuple[str, str], observer: Observer,
                                        session: Callable[[str], ZenohBus], forged: str) -> None:
    truck = session("truck-1")
    own = KEYS.truck_state("truck-1")
    observer.settle(truck, own)
    truck.put(forged, b"{}")  # another truck's report, a route, a status, a task: denied
    truck.put(own, b"{}")  # its own state: allowed, after it
    assert observer.wait_for(lambda: own in observer.keys)
    assert (forged in observer.keys) is not denied(router)


def test_a_truck_declares_only_its_own_liveliness_token(
        router: tuple[str, str], observer: Observer,
        session: Callable[[str], ZenohBus]) -> None:
    truck = session("truck-1")
    truck.token(KEYS.alive_truck("truck-2"))  # posing as another truck: denied
    truck.token(KEYS.alive_dispatcher("dispatcher-1"))  # or as a dispatcher: denied
    truck.token(KEYS.alive_truck("truck-1"))  # its own: allowed, after them
    assert observer.wait_for(lambda: KEYS.alive_truck("truck-1") in observer.alive)
    observer.settle(truck, KEYS.truck_state("truck-1"))  # later than the tokens, same order
    assert (KEYS.alive_truck("truck-2") in observer.alive) is not denied(router)


def test_a_truck_hears_only_its_own_route(router: tuple[str, str],
                                          session: Callable[[str], ZenohBus]) -> None:
    dispatcher, truck = session("dispatcher-1"), session("truck-1")
    heard: list[str] = []
    cond = threading.Condition()

    def on(key: str, _: bytes) -> None:
        with cond:
            heard.append(key)
            cond.notify_all()

    truck.subscribe(KEYS.truck_routes_all(), on)  # every truck's routes: denied, a wildcard
    truck.subscribe(KEYS.truck_route("truck-2"), on)  # another truck's: denied
    truck.subscribe(KEYS.truck_route("truck-1"), on)  # its own: allowed
    for _ in range(100):  # the subscription reaches the router
        dispatcher.put(KEYS.truck_route("truck-1"), b"{}")
        with cond:
            if cond.wait_for(lambda: KEYS.truck_route("truck-1") in heard, 0.1):
                heard.clear()
                break
    else:
        pytest.fail("truck-1 never got its own route")
    dispatcher.put(KEYS.truck_route("truck-2"), b"{}")  # not for truck-1's ears
    dispatcher.put(KEYS.truck_route("truck-1"), b"{}")  # its own, after it
    with cond:
        assert cond.wait_for(lambda: heard.count(KEYS.truck_route("truck-1")) >= (
            1 if denied(router) else 2), WAIT_S)  # open: the wildcard hears it too
    assert (KEYS.truck_route("truck-2") in heard) is not denied(router)


def test_a_truck_cannot_answer_route_requests(router: tuple[str, str], observer: Observer,
                                              session: Callable[[str], ZenohBus]) -> None:
    truck, operator = session("truck-1"), session("operator")
    truck.queryable(KEYS.plan(), lambda q: q.reply(q.key, b"forged"))  # posing as dispatcher
    observer.settle(truck, KEYS.truck_state("truck-1"))  # sent after the declaration
    replies = [r for r in operator.get(KEYS.plan(), b"{}", timeout_s=2.0) if r.ok]
    assert (replies == []) is denied(router), replies


def test_a_dashboard_only_listens(router: tuple[str, str], observer: Observer,
                                  session: Callable[[str], ZenohBus]) -> None:
    dashboard = session("dashboard")
    probe = f"{KEYS.root}/query/probe"
    observer.answer(probe)
    for _ in range(100):  # the observer's queryable reaches the router
        if any(r.ok for r in dashboard.get(probe, b"", timeout_s=0.5)):
            break
    else:
        pytest.fail("the dashboard's read query never got through")
    with observer._cond:
        observer.queries.clear()
    dashboard.put(KEYS.task("t-dash"), b"{}")  # a haul task from a dashboard: denied
    dashboard.put(KEYS.terrain_updates(), b"{}")  # a terrain update: denied
    dashboard.get(probe, b"", timeout_s=2.0)  # a read: allowed, after them
    assert observer.wait_for(lambda: probe in observer.queries)
    assert (KEYS.task("t-dash") in observer.keys) is not denied(router)
    assert (KEYS.terrain_updates() in observer.keys) is not denied(router)


def test_an_operator_puts_tasks_and_terrain_updates(router: tuple[str, str],
                                                    observer: Observer,
                                                    session: Callable[[str], ZenohBus]) -> None:
    operator = session("operator")
    observer.settle(operator, KEYS.task("t-op-0"))
    operator.put(KEYS.truck_route("truck-1"), b"{}")  # a route from an operator: denied
    operator.put(KEYS.terrain_updates(), b"{}")  # allowed, after it
    assert observer.wait_for(lambda: KEYS.terrain_updates() in observer.keys)
    assert (KEYS.truck_route("truck-1") in observer.keys) is not denied(router)


def test_an_identity_in_no_role_can_do_nothing(router: tuple[str, str], observer: Observer,
                                               session: Callable[[str], ZenohBus]) -> None:
    """A user the router knows (a valid password) whom no subject lists: with the rules,
    nothing it sends gets through. It has no allowed message to follow the denied one, so
    here (only) the denial is a bounded wait: repeated puts for 2 s, none arrives; without
    the rules the first ones arrive within that time."""
    stranger = session("stranger")
    key = KEYS.task("t-stranger")
    got = False
    for _ in range(20):
        stranger.put(key, b"{}")
        if observer.wait_for(lambda: key in observer.keys, 0.1):
            got = True
            break
    assert got is not denied(router)


def test_a_wrong_password_or_none_is_refused_at_once(router: tuple[str, str],
                                                     session: Callable[[str], ZenohBus]) -> None:
    with pytest.raises(ConnectionError) as info:
        session("truck-1", "not-the-password")
    assert "not-the-password" not in str(info.value)  # a secret never in an error
    with pytest.raises(ConnectionError):
        ZenohBus(client_config([router[0]]))  # no credentials at all


def test_the_shipped_router_file_is_the_generators_output_for_the_demo_site() -> None:
    deploy = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
    proc = subprocess.run([sys.executable, "-m", "dispatcher.cli", "acl", "--site", "demo",
                           "--dispatchers", "dispatcher-1,dispatcher-2"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (deploy / "router.json5").read_text()
    names = (deploy / "identities.txt").read_text().split()
    assert names[:2] == ["dispatcher-1", "dispatcher-2"] and "truck-12" in names


def test_adding_a_truck_adds_exactly_its_rules() -> None:
    from dispatcher.acl import access_control, identities

    before = access_control(KEYS, identities(["truck-1", "truck-2"]))
    after = access_control(KEYS, identities(["truck-1", "truck-2", "truck-3"]))
    ids = {r["id"] for r in before["rules"]}
    new = [r for r in after["rules"] if r["id"] not in ids]
    assert {r["id"].split(".")[0] for r in new} == {"truck-3"}
    assert all("truck-3" in k or k == KEYS.plan() for r in new for k in r["key_exprs"])
    assert [r for r in after["rules"] if r["id"] in ids] == before["rules"]
    assert [s for s in after["subjects"] if s not in before["subjects"]] == [
        {"id": "truck-3", "cert_common_names": ["truck-3"]}]
    sims = {p["id"]: p for p in after["policies"]}["fleet-sims-may"]
    assert {r for r in sims["rules"] if r.startswith("truck-3.")} == {r["id"] for r in new}
    assert after["default_permission"] == "deny"
