"""End to end over real Zenoh sessions on loopback: ``pitdispatch serve`` and ``Server``.

Every session listens or connects on 127.0.0.1 with explicit ports and has
multicast scouting off (``ZenohBus`` forces it; ``client_config`` and the
service's config set it too). Every wait is on an event or a queue with a
timeout; every loop is bounded. The oracle for a route is
``planner.answer.answer`` called here, without distance fields, with the same
terrain (the site's, roads applied), cells, profile and the site's planner
defaults: on the demo's roads a drivable polyline, compared point by point.
Tests of service mechanics on arbitrary cells serve the demo without roads
(``OPEN``), where every cell is open ground.

- a shared ``pitdispatch serve --workers 1`` (module scope) answers route
  queries, refuses bad input with the right codes, plans a haul task and
  serves ``/metrics``; SIGINT stops it with status 0;
- a serve that cannot start (listen or metrics port taken, no router to
  connect to) exits 1 with one error line and no traceback;
- SIGTERM on another serve process: the liveliness token goes, a request in
  flight at that moment is still answered, the process exits 0. The request
  is held in flight deterministically by SIGSTOP-ing the planning worker
  process until the token has gone;
- an in-process :class:`~dispatcher.server.Server` with ``queue_bound=1``
  refuses concurrent requests with ``overloaded``, each exactly once;
- a terrain update re-routes a truck's haul leg around the blocked cells;
- two serve processes in client mode on one test router split 12 haul tasks
  by self-select on the named truck, each route published exactly once; a
  task is ``done`` only once its truck reports it has dumped; with one idle
  truck, two unnamed tasks (one for each dispatcher) do not both get it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
import time
import urllib.request
import zlib
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from bus_wait import settle
from cli_child import PITDISPATCH, CliProcess

from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    Metrics,
    Point,
    Region,
    Route,
    RouteRequest,
    TaskStatus,
    TerrainOp,
    TerrainUpdate,
    TripReport,
    TruckState,
    decode,
    encode,
)
from dispatcher.server import Server
from dispatcher.settings import ServiceSettings
from dispatcher.site import Site, builtin_site
from dispatcher.transport import Reply
from dispatcher.transport.zenoh_bus import ZenohBus, client_config
from planner import PlanResult
from planner.answer import answer
from planner.fields import FieldSet
from planner.terrain import Terrain

WAIT_S = 10.0  # the longest any single event is waited for
START_S = 60.0  # a serve process's start, bounded
STOP_S = 20.0  # SIGTERM to exit, bounded
GET_S = 10.0  # query timeout
KEYS = Keys("mine", "demo")
OPEN = builtin_site("demo", roads=False)  # no roads, all open ground: arbitrary cells


# -- helpers -------------------------------------------------------------------------
def pick_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(tmp: Path, make_args: Callable[[], list[str]], name: str) -> CliProcess:
    """Start ``pitdispatch serve make_args()`` and wait for its ``serving`` line.

    A start that fails (a picked port taken meanwhile) is retried with fresh
    arguments, three times at most.
    """
    failures: list[str] = []
    for attempt in range(3):
        sp = CliProcess(["serve", *make_args()], tmp / f"{name}-{attempt}.stderr")
        if sp.wait_line("serving", START_S) is not None:
            return sp
        rc = sp.stop(timeout=5.0)
        failures.append(f"attempt {attempt}: exit {rc}; stdout {sp.lines}; stderr:\n"
                        f"{sp.stderr()}")
    raise RuntimeError("pitdispatch serve did not start:\n" + "\n".join(failures))


def processes() -> dict[int, tuple[int, str]]:
    """``{pid: (parent pid, command line)}`` of every process, read from /proc."""
    out: dict[int, tuple[int, str]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone meanwhile
            continue
        out[int(entry.name)] = (int(stat[stat.rindex(")") + 2:].split()[1]), cmd)
    return out


def planning_workers(serve_pid: int) -> list[int]:
    """The ProcessPool workers of a serve process: the children of its forkserver."""
    procs = processes()
    servers = [p for p, (pp, cmd) in procs.items() if pp == serve_pid and "forkserver" in cmd]
    assert len(servers) == 1, {p: v for p, v in procs.items() if v[0] == serve_pid}
    return [p for p, (pp, _) in procs.items() if pp == servers[0]]


class Collector:
    """Handler calls gathered under a condition; wait for a predicate with a timeout."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def add(self, item: Any) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def on_put(self, key: str, payload: bytes) -> None:
        self.add((key, payload))

    def on_alive(self, key: str, alive: bool) -> None:
        self.add((key, alive))

    def wait_for(self, pred: Callable[[list[Any]], bool], timeout: float = WAIT_S,
                 what: str = "items") -> list[Any]:
        with self._cond:
            ok = self._cond.wait_for(lambda: pred(self.items), timeout)
            items = list(self.items)
        assert ok, f"timed out after {timeout} s waiting for {what}; got {items!r}"
        return items


def request(request_id: str, start: dict[str, Any], goal: dict[str, Any],
            **extra: Any) -> bytes:
    return encode(RouteRequest(request_id=request_id, start=Point(**start),
                               goal=Point(**goal), **extra))


def one_reply(replies: list[Reply]) -> Reply:
    assert len(replies) == 1, replies
    return replies[0]


def route_of(replies: list[Reply]) -> Route:
    r = one_reply(replies)
    assert r.ok, r.payload
    return decode(Route, r.payload)


def error_of(replies: list[Reply]) -> Error:
    r = one_reply(replies)
    assert not r.ok, r.payload
    return decode(Error, r.payload)


def assert_route_matches(route: Route, oracle: PlanResult) -> None:
    """The wire route is the oracle's plan (JSON floats round-trip exactly)."""
    assert route.terrain_version == oracle.terrain_version
    assert route.eta_s == pytest.approx(oracle.planned_eta_s, rel=1e-12)
    assert route.cruise_eta_s == pytest.approx(oracle.eta_s, rel=1e-12)
    assert route.cost == pytest.approx(oracle.cost, rel=1e-12)
    assert route.length_m == pytest.approx(oracle.length_m, rel=1e-12)
    assert len(route.waypoints) == len(oracle.waypoints)
    flat = [v for w in route.waypoints for v in w]
    assert flat == pytest.approx([v for w in oracle.waypoints for v in w], rel=1e-12)
    assert route.drivable == (True if oracle.drivable else None)
    assert route.speed_limits_mps == oracle.speed_limits_mps


@pytest.fixture(scope="module")
def site() -> Site:
    return builtin_site("demo")


def oracle(site: Site, start: Any, goal: Any, profile: str, terrain: Terrain | None = None
           ) -> PlanResult:
    """planner.answer.answer with the dispatcher's inputs and no distance fields: on the
    demo's roads the drivable polyline of the search's grid path."""
    t = terrain or site.terrain
    return answer(t, start, goal, site.profile(profile), site.planner.options(),
                  fields=FieldSet(t.version))


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[CliProcess, str, int]]:
    """A ``pitdispatch serve`` shared by the tests that do not stop it: (process, endpoint,
    metrics port)."""
    tmp = tmp_path_factory.mktemp("serve")
    ports: dict[str, int] = {}

    def args() -> list[str]:
        ports.update(zenoh=pick_port(), metrics=pick_port())
        return ["--listen", f"tcp/127.0.0.1:{ports['zenoh']}", "--workers", "1",
                "--metrics-port", str(ports["metrics"])]

    sp = start_serve(tmp, args, "shared")
    try:
        yield sp, f"tcp/127.0.0.1:{ports['zenoh']}", ports["metrics"]
    finally:
        rc = sp.stop(sig=signal.SIGINT)  # Ctrl-C stops it as cleanly as SIGTERM
        assert rc == 0, f"exit {rc}; stderr:\n{sp.stderr()}"
        assert sp.wait_line("stopped", 5.0) is not None, sp.lines


@pytest.fixture
def client(served: tuple[CliProcess, str, int]) -> Iterator[ZenohBus]:
    bus = ZenohBus(client_config([served[1]]))
    try:
        yield bus
    finally:
        bus.close()


# -- 1. a serve process -------------------------------------------------------------
def test_route_query_matches_the_planner_then_comes_from_the_cache(
        client: ZenohBus, site: Site) -> None:
    payload = request("q-park-dump", {"location": "park"}, {"location": "dump-1"})
    first = route_of(client.get(KEYS.plan(), payload, timeout_s=GET_S))
    want = oracle(site, "park", "dump-1", "loaded")
    assert_route_matches(first, want)
    assert (first.route_id, first.revision, first.request_id) == ("rq-q-park-dump", 1,
                                                                    "q-park-dump")
    assert first.profile == "loaded" and first.algorithm == want.algorithm
    assert first.header.sender == "dispatcher-1"
    assert not first.cache_hit

    again = route_of(client.get(KEYS.plan(), payload, timeout_s=GET_S))
    assert again.cache_hit
    assert_route_matches(again, want)
    assert again.header.seq > first.header.seq


@pytest.mark.parametrize(("payload", "code", "field"), [
    (b"not json", ErrorCode.BAD_REQUEST, None),
    (b'{"request_id": "u1", "start": {"location": "park"}, "goal": {"location": "crusher"},'
     b' "colour": "red"}', ErrorCode.BAD_REQUEST, "colour"),
    (request("u2", {"location": "park"}, {"location": "nowhere"}),
     ErrorCode.UNKNOWN_LOCATION, "goal"),
    (request("u3", {"x": -1000.0, "y": 5.0}, {"location": "crusher"}),
     ErrorCode.OUT_OF_BOUNDS, "start"),
    (request("u4", {"location": "park"}, {"cell": [500, 3]}), ErrorCode.OUT_OF_BOUNDS, "goal"),
    (b'{"request_id": "a/b", "start": {"location": "park"}, "goal": {"location": "crusher"}}',
     ErrorCode.BAD_REQUEST, "request_id"),
    (request("u5", {"location": "park"}, {"location": "crusher"}, profile="hover"),
     ErrorCode.BAD_REQUEST, "profile"),
], ids=["not-json", "unknown-field", "unknown-location", "off-map-world", "off-map-cell",
        "slash-in-id", "unknown-profile"])
def test_bad_route_requests_get_one_error_with_the_code(
        client: ZenohBus, payload: bytes, code: ErrorCode, field: str | None) -> None:
    err = error_of(client.get(KEYS.plan(), payload, timeout_s=GET_S))
    assert err.code == code, err
    assert err.field == field, err


def test_bad_haul_tasks_fail_with_the_code(client: ZenohBus) -> None:
    statuses = Collector()
    client.subscribe(KEYS.task_status_all(), statuses.on_put)
    settle(client, probe="test/settle/bad-tasks")
    base = {"origin": {"location": "shovel-1"}, "destination": {"location": "crusher"}}
    cases = {
        "bad-neg": ({**base, "task_id": "bad-neg", "truck_id": "truck-5", "payload_t": -5.0},
                    ErrorCode.BAD_REQUEST, "payload_t"),
        "bad-loc": ({**base, "task_id": "bad-loc", "truck_id": "truck-6",
                     "destination": {"location": "nowhere"}},
                    ErrorCode.UNKNOWN_LOCATION, "destination"),
        "bad-truck": ({**base, "task_id": "bad-truck", "truck_id": "truck-99"},
                      ErrorCode.BAD_REQUEST, "truck_id"),
        "bad-key": ({**base, "task_id": "other-id", "truck_id": "truck-7"},
                    ErrorCode.BAD_REQUEST, "task_id"),
    }
    for key_id, (body, _, _) in cases.items():
        client.put(KEYS.task(key_id), json.dumps(body).encode())
    client.put(KEYS.task("bad-json"), b"{not json")

    ours = {*cases, "bad-json"}

    def failed(items: list[Any]) -> dict[str, TaskStatus]:
        out = {}
        for key, payload in items:
            s = decode(TaskStatus, payload)
            if s.status == "failed" and key.split("/")[-2] in ours:
                out[key.split("/")[-2]] = s
        return out

    items = statuses.wait_for(lambda it: len(failed(it)) == len(cases) + 1,
                              what="a failed status for every bad task")
    got = failed(items)
    for key_id, (_, code, field) in cases.items():
        s = got[key_id]
        assert s.task_id == key_id and s.error is not None
        assert (s.error.code, s.error.field) == (code, field), s.error
        assert s.header.sender == "dispatcher-1"
    assert got["bad-json"].error is not None
    assert got["bad-json"].error.code == ErrorCode.BAD_REQUEST
    # malformed tasks fail at once; well-formed ones are accepted first
    accepted = {k.split("/")[-2] for k, p in items
                if decode(TaskStatus, p).status == "accepted" and k.split("/")[-2] in ours}
    assert accepted == {"bad-loc", "bad-truck"}


def test_haul_task_statuses_and_both_routes_reach_the_truck(
        client: ZenohBus, site: Site) -> None:
    statuses, routes = Collector(), Collector()
    client.subscribe(KEYS.task_status("haul-t3"), statuses.on_put)
    client.subscribe(KEYS.truck_route("truck-3"), routes.on_put)
    settle(client, probe="test/settle/haul")
    task = HaulTask(task_id="haul-t3", origin=Point(location="shovel-2"),
                    destination=Point(location="crusher"), truck_id="truck-3", payload_t=220.0)
    client.put(KEYS.task("haul-t3"), encode(task))

    seen = statuses.wait_for(lambda it: any(decode(TaskStatus, p).status == "assigned"
                                            for _, p in it), what="status assigned")
    got = [decode(TaskStatus, p) for _, p in seen]
    assert [s.status for s in got] == ["accepted", "planned", "assigned"]
    assert all(s.task_id == "haul-t3" and s.truck_id == "truck-3" for s in got[1:])
    assert [s.header.seq for s in got] == sorted(s.header.seq for s in got)

    legs = [decode(Route, p) for _, p in routes.wait_for(lambda it: len(it) >= 2,
                                                         what="two routes")]
    assert [(r.route_id, r.leg, r.revision) for r in legs] == [
        ("haul-t3.to_origin", "to_origin", 1), ("haul-t3.haul", "haul", 1)]
    assert all(r.task_id == "haul-t3" and r.truck_id == "truck-3" for r in legs)
    # the oracle: an empty truck from its start (park) to the origin, then the loaded haul
    assert_route_matches(legs[0], oracle(site, "park", "shovel-2", "empty"))
    assert_route_matches(legs[1], oracle(site, "shovel-2", "crusher", "loaded"))
    assert (legs[0].profile, legs[1].profile) == ("empty", "loaded")
    assert got[1].eta_s == pytest.approx(legs[0].eta_s + legs[1].eta_s, rel=1e-12)
    assert got[2].route_ids == ("haul-t3.to_origin", "haul-t3.haul")


def test_metrics_over_http_count_the_requests(
        served: tuple[CliProcess, str, int], client: ZenohBus) -> None:
    route_of(client.get(KEYS.plan(), request("m-1", {"location": "shovel-3"},
                                             {"location": "park"}), timeout_s=GET_S))
    error_of(client.get(KEYS.plan(), b"[]", timeout_s=GET_S))
    url = f"http://127.0.0.1:{served[2]}/metrics"
    with urllib.request.urlopen(url, timeout=5.0) as resp:
        assert resp.status == 200
        text = resp.read().decode()
    samples = {m["labels"]: float(m["value"]) for m in (
        re.match(r'pitdispatch_requests_total\{(?P<labels>[^}]*)\} (?P<value>\S+)$', line)
        for line in text.splitlines()) if m}
    ok = 'dispatcher="dispatcher-1",kind="route",outcome="ok"'
    bad = 'dispatcher="dispatcher-1",kind="route",outcome="bad_request"'
    assert samples.get(ok, 0) >= 1, samples
    assert samples.get(bad, 0) >= 1, samples
    assert re.search(r'^pitdispatch_workers\{dispatcher="dispatcher-1"\} 1\.0$', text, re.M)


# -- 1e. SIGTERM --------------------------------------------------------------------
def test_sigterm_withdraws_the_token_answers_in_flight_and_exits_0(
        tmp_path: Path, site: Site) -> None:
    ports: dict[str, int] = {}

    def args() -> list[str]:
        ports["zenoh"] = pick_port()
        return ["--listen", f"tcp/127.0.0.1:{ports['zenoh']}", "--workers", "1",
                "--dispatcher-id", "d-term"]

    sp = start_serve(tmp_path, args, "sigterm")
    stopped: list[int] = []
    try:
        workers = planning_workers(sp.proc.pid)
        assert len(workers) == 1, workers
        with ZenohBus(client_config([f"tcp/127.0.0.1:{ports['zenoh']}"])) as bus:
            alive, metrics = Collector(), Collector()
            bus.watch_alive(KEYS.alive_dispatchers_all(), alive.on_alive)
            bus.subscribe(KEYS.metrics("d-term"), metrics.on_put)
            token = KEYS.alive_dispatcher("d-term")
            alive.wait_for(lambda it: (token, True) in it, what="the token")

            # hold the next plan in flight: the one planning worker is stopped
            os.kill(workers[0], signal.SIGSTOP)
            stopped.append(workers[0])
            replies: list[list[Reply]] = []
            getter = threading.Thread(target=lambda: replies.append(bus.get(
                KEYS.plan(), request("slow", {"location": "shovel-1"}, {"location": "dump-1"}),
                timeout_s=30.0)), daemon=True)
            getter.start()
            metrics.wait_for(lambda it: any(decode(Metrics, p).queue_depth >= 1 for _, p in it),
                             what="a Metrics message with the plan in flight")

            t0 = time.monotonic()
            sp.proc.send_signal(signal.SIGTERM)
            alive.wait_for(lambda it: (token, False) in it, what="the token withdrawn")
            assert getter.is_alive(), "the reply came while the worker was stopped"
            os.kill(workers[0], signal.SIGCONT)
            stopped.clear()

            getter.join(timeout=20.0)
            assert not getter.is_alive() and replies, "the in-flight request got no answer"
            assert_route_matches(route_of(replies[0]), oracle(site, "shovel-1", "dump-1",
                                                              "loaded"))
            rc = sp.proc.wait(timeout=STOP_S)
            elapsed = time.monotonic() - t0
        assert rc == 0, sp.stderr()
        assert elapsed < STOP_S
        assert sp.wait_line("stopped", 5.0) is not None, sp.lines
    finally:
        for pid in stopped:
            os.kill(pid, signal.SIGCONT)
        rc2 = sp.stop()
    assert rc2 == 0, sp.stderr()


@pytest.mark.parametrize("taken", ["listen", "metrics", "connect"])
def test_serve_that_cannot_start_exits_1_with_one_line(taken: str, tmp_path: Path) -> None:
    """A port in use and a router not there are both ``unavailable`` (cli/output.py)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        free = pick_port()
        args = {"listen": ["--listen", f"tcp/127.0.0.1:{port}"],
                "metrics": ["--listen", f"tcp/127.0.0.1:{free}", "--metrics-port", str(port)],
                "connect": ["--connect", f"tcp/127.0.0.1:{free}", "--connect-timeout", "0"]
                }[taken]
        env = {k: v for k, v in os.environ.items() if not k.upper().startswith("PITDISPATCH_")}
        done = subprocess.run([str(PITDISPATCH), "serve", "--workers", "0", *args,
                               "--data-dir", str(tmp_path)], env=env,
                              capture_output=True, text=True, timeout=START_S,
                              stdin=subprocess.DEVNULL)
    assert done.returncode == 1, done
    assert "Traceback" not in done.stderr, done.stderr
    assert re.fullmatch(r"pitdispatch: error \[unavailable\]: [^\n]+\n", done.stderr), done.stderr
    assert ".rs:" not in done.stderr, done.stderr
    assert str(port if taken != "connect" else free) in done.stderr
    assert "serving" not in done.stdout


# -- in-process services ------------------------------------------------------------
@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No ``PITDISPATCH_*`` variable reaches an in-process ServiceSettings."""
    for name in list(os.environ):
        if name.upper().startswith("PITDISPATCH_"):
            monkeypatch.delenv(name)


def open_service(settings_kw: dict[str, Any], site: Site | None = None
                 ) -> tuple[Server, str]:
    """A router-mode Server on a fresh loopback port (retried if the port was taken), on
    ``site`` (default: the settings' site, the built-in demo with its roads)."""
    error: Exception | None = None
    for _ in range(3):
        endpoint = f"tcp/127.0.0.1:{pick_port()}"
        try:
            settings = ServiceSettings(listen=[endpoint], **settings_kw)
            return Server(settings, site).start(), endpoint
        except ConnectionError as exc:
            error = exc
    raise RuntimeError("no in-process Server after 3 ports") from error


def free_cell_pairs(site: Site, n: int) -> list[tuple[tuple[int, int], tuple[int, int],
                                                        PlanResult]]:
    """``n`` distinct (start, goal) pairs of cells with a route, and the oracle's route."""
    import numpy as np

    t = site.terrain
    rng = np.random.default_rng(20240611)
    pairs: list[tuple[tuple[int, int], tuple[int, int], PlanResult]] = []
    seen: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    for _ in range(20 * n):
        if len(pairs) == n:
            break
        a = (int(rng.integers(t.cols)), int(rng.integers(t.rows)))
        b = (int(rng.integers(t.cols)), int(rng.integers(t.rows)))
        if a == b or (a, b) in seen or t.blocked[a[1], a[0]] or t.blocked[b[1], b[0]]:
            continue
        seen.add((a, b))
        try:
            pairs.append((a, b, oracle(site, a, b, "loaded")))
        except Exception:  # unreachable on this pit (cliffs): pick another pair
            continue
    assert len(pairs) == n
    return pairs


def test_overload_each_request_answered_once_some_overloaded(clean_env: None,
                                                            tmp_path: Path) -> None:
    # arbitrary cells: the open demo, as on the roads almost every cell is forbidden ground
    svc, endpoint = open_service({"workers": 0, "queue_bound": 1, "data_dir": tmp_path},
                                 site=OPEN)
    try:
        pairs = free_cell_pairs(OPEN, 40)
        with ZenohBus(client_config([endpoint])) as bus:
            route_of(bus.get(KEYS.plan(), request("warm", {"cell": list(pairs[0][0])},
                                                  {"cell": list(pairs[0][0])}),
                             timeout_s=GET_S))  # connected and served
            barrier = threading.Barrier(len(pairs), timeout=WAIT_S)
            answers: dict[int, list[Reply]] = {}

            def ask(i: int) -> None:
                a, b, _ = pairs[i]
                body = request(f"o-{i}", {"cell": list(a)}, {"cell": list(b)})
                barrier.wait()
                answers[i] = bus.get(KEYS.plan(), body, timeout_s=GET_S)

            threads = [threading.Thread(target=ask, args=(i,), daemon=True)
                       for i in range(len(pairs))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=GET_S + WAIT_S)
            assert not any(t.is_alive() for t in threads)
        assert sorted(answers) == list(range(len(pairs)))
        overloaded = ok = 0
        for i, replies in answers.items():
            r = one_reply(replies)
            if r.ok:
                route = decode(Route, r.payload)
                assert route.request_id == f"o-{i}" and not route.cache_hit
                assert_route_matches(route, pairs[i][2])
                ok += 1
            else:
                err = decode(Error, r.payload)
                assert err.code == ErrorCode.OVERLOADED, err
                overloaded += 1
        assert overloaded >= 1 and ok >= 1, (ok, overloaded)
        counts = svc.metrics.snapshot(svc.dispatcher.headers.next(), "", 0)
        assert counts.requests.get("route:ok") == ok + 1  # and the warm-up
        assert counts.errors.get("overloaded") == overloaded
    finally:
        svc.close()


def test_terrain_update_reroutes_the_haul_leg(site: Site, clean_env: None,
                                              tmp_path: Path) -> None:
    svc, endpoint = open_service({"workers": 0, "data_dir": tmp_path})
    try:
        with ZenohBus(client_config([endpoint])) as bus:
            routes, statuses = Collector(), Collector()
            bus.subscribe(KEYS.truck_route("truck-1"), routes.on_put)
            bus.subscribe(KEYS.task_status("reroute-1"), statuses.on_put)
            settle(bus, probe="test/settle/reroute")
            bus.put(KEYS.task("reroute-1"), encode(HaulTask(
                task_id="reroute-1", origin=Point(location="shovel-1"),
                destination=Point(location="crusher"), truck_id="truck-1")))
            first = [decode(Route, p) for _, p in routes.wait_for(lambda it: len(it) >= 2,
                                                                  what="two routes")]
            haul = next(r for r in first if r.route_id == "reroute-1.haul")
            t = site.terrain
            cells = [t.cell_of_world(x, y) for x, y, _ in haul.waypoints]
            start, goal = cells[0], cells[-1]
            assert (start, goal) == (t.cell_of_location("shovel-1"),
                                     t.cell_of_location("crusher"))

            # block a 3 x 3 square on the middle of the haul, far from both ends, and the
            # oracle must still find a way around it
            blocked_terrain = rect = None
            for frac in (0.5, 0.4, 0.6, 0.3, 0.7):
                c, r = cells[int(len(cells) * frac)]
                rect = (c - 1, r - 1, c + 1, r + 1)
                if any(max(abs(e[0] - c), abs(e[1] - r)) <= 3 for e in (start, goal)):
                    continue
                mask = t.blocked.copy()
                mask[rect[1]:rect[3] + 1, rect[0]:rect[2] + 1] = True
                candidate = t.replace(blocked=mask)
                try:
                    want = oracle(site, start, goal, "loaded", candidate)
                except Exception:
                    continue
                blocked_terrain = candidate
                break
            assert blocked_terrain is not None and rect is not None
            blocked_cells = {(c, r) for c in range(rect[0], rect[2] + 1)
                             for r in range(rect[1], rect[3] + 1)}
            assert blocked_cells & set(cells)

            bus.put(KEYS.terrain_updates(), encode(TerrainUpdate(
                update_id="slide-1", ops=(TerrainOp(op="block", region=Region(rect=rect)),))))
            items = routes.wait_for(
                lambda it: any(decode(Route, p).route_id == "reroute-1.haul"
                               and decode(Route, p).revision == 2 for _, p in it),
                what="revision 2 of the haul")
            rev2 = next(r for r in (decode(Route, p) for _, p in items)
                        if r.route_id == "reroute-1.haul" and r.revision == 2)
            new_cells = {t.cell_of_world(x, y) for x, y, _ in rev2.waypoints}
            assert not new_cells & blocked_cells
            assert rev2.terrain_version != haul.terrain_version
            assert rev2.terrain_version == blocked_terrain.version
            assert_route_matches(rev2, want)
            assert (rev2.task_id, rev2.truck_id, rev2.leg) == ("reroute-1", "truck-1", "haul")
    finally:
        svc.close()


# -- 4. two dispatchers on one router -----------------------------------------------
def crc_owner(some_id: str, ids: Sequence[str]) -> str:
    """The documented self-selection: index crc32(id) % n of the sorted alive ids."""
    return sorted(ids)[zlib.crc32(some_id.encode()) % len(ids)]


def one_idle_truck_two_unnamed_tasks(bus: ZenohBus, statuses: Collector, routes: Collector,
                                     ids: Sequence[str]) -> None:
    """Every truck is busy; truck-1 finishes its task, then two unnamed tasks come, one for
    each dispatcher: only truck-1's owner assigns it, the other task waits."""
    def status_list(task_id: str) -> list[TaskStatus]:
        return [st for _, p in statuses.wait_for(lambda _: True)
                if (st := decode(TaskStatus, p)).task_id == task_id]

    haul = next(decode(Route, p) for _, p in routes.wait_for(lambda _: True)
                if decode(Route, p).route_id == "split-1.haul")
    bus.put(KEYS.truck_trip("truck-1"), encode(TripReport(
        header=Header(sender="truck-1", seq=1, stamp=datetime.now(UTC)), truck_id="truck-1",
        route_id=haul.route_id, revision=1, task_id="split-1", leg="haul", loaded=True,
        planned_eta_s=haul.eta_s, travel_time_s=haul.eta_s, length_m=haul.length_m)))
    x, y, z = haul.waypoints[-1]
    bus.put(KEYS.truck_state("truck-1"), encode(TruckState(
        header=Header(sender="truck-1", seq=2, stamp=datetime.now(UTC)), truck_id="truck-1",
        x=x, y=y, z=z, status="idle")))
    statuses.wait_for(lambda it: any(st.status == "done" for st in status_list("split-1")),
                      what="split-1 done once truck-1 has dumped")
    token = bus.token(KEYS.alive_truck("truck-1"))  # the only truck alive, and free
    try:
        pair = {crc_owner(t, ids): t for t in (f"one-{i}" for i in range(1, 40))}
        assert set(pair) == set(ids)
        keeper = crc_owner("truck-1", ids)
        tasks = {d: HaulTask(task_id=t, origin=Point(location="shovel-1"),
                             destination=Point(location="crusher")) for d, t in pair.items()}
        for task in tasks.values():
            bus.put(KEYS.task(task.task_id), encode(task))
        got = statuses.wait_for(
            lambda _: any(st.status == "assigned" for st in status_list(pair[keeper])),
            what="truck-1's owner assigns its task")
        assert got
        other = next(d for d in ids if d != keeper)
        n = len(status_list(pair[other]))
        bus.put(KEYS.task(pair[other]), encode(tasks[other]))  # a repeat: its status again
        statuses.wait_for(lambda _: len(status_list(pair[other])) > n,
                          what="the other task's status again")
        for d, t in pair.items():
            seen = status_list(t)
            assert {st.header.sender for st in seen} == {d}, seen
            assigned = [st for st in seen if st.status == "assigned"]
            if d == keeper:
                assert [st.truck_id for st in assigned] == ["truck-1"], seen
            else:  # its owner has no free truck of its own: it waits
                assert assigned == [] and seen[-1].status == "accepted", seen
    finally:
        token.close()


def test_two_dispatchers_split_tasks_and_publish_each_route_once(
        tmp_path: Path, zenoh_router: str, site: Site) -> None:
    ids = ("d1", "d2")
    procs: list[CliProcess] = []
    failures: list[BaseException] = []

    def start(d: str) -> None:
        try:
            procs.append(start_serve(tmp_path, lambda: ["--connect", zenoh_router,
                                                        "--workers", "0", "--dispatcher-id", d],
                                     d))
        except BaseException as exc:
            failures.append(exc)

    try:
        starters = [threading.Thread(target=start, args=(d,), daemon=True) for d in ids]
        for t in starters:
            t.start()
        for t in starters:
            t.join(timeout=START_S * 3)
        assert len(procs) == 2, failures

        with ZenohBus(client_config([zenoh_router])) as bus:
            alive, routes, statuses, metrics = Collector(), Collector(), Collector(), Collector()
            bus.watch_alive(KEYS.alive_dispatchers_all(), alive.on_alive)
            bus.subscribe(KEYS.truck_routes_all(), routes.on_put)
            bus.subscribe(KEYS.task_status_all(), statuses.on_put)
            bus.subscribe(KEYS.metrics_all(), metrics.on_put)
            alive.wait_for(lambda it: all((KEYS.alive_dispatcher(d), True) in it for d in ids),
                           what="both dispatchers alive")
            settle(bus, probe="test/settle/two")
            # each dispatcher sees the other's token (the test's session seeing both is not
            # enough: a token reaches each dispatcher in its own time) before tasks come
            metrics.wait_for(lambda it: {m.dispatcher_id for m in (decode(Metrics, p)
                                                                   for _, p in it)
                                         if m.dispatchers_alive == len(ids)} == set(ids),
                             what="each dispatcher seeing the other")

            tasks = {f"split-{i}": f"truck-{i}" for i in range(1, 13)}
            # a task naming a truck is handled by the truck's owner
            owner = {tid: crc_owner(truck, ids) for tid, truck in tasks.items()}
            assert set(owner.values()) == set(ids)  # these trucks split between the two
            locations = ("shovel-1", "shovel-2", "shovel-3")
            for i, (tid, truck) in enumerate(tasks.items()):
                bus.put(KEYS.task(tid), encode(HaulTask(
                    task_id=tid, origin=Point(location=locations[i % 3]),
                    destination=Point(location="crusher" if i % 2 else "dump-1"),
                    truck_id=truck)))

            def route_ids(items: list[Any]) -> set[str]:
                return {decode(Route, p).route_id for _, p in items}

            routes.wait_for(lambda it: len(route_ids(it)) == 2 * len(tasks), timeout=15.0,
                            what="both routes of every task")
            statuses.wait_for(lambda it: {decode(TaskStatus, p).task_id for _, p in it
                                          if decode(TaskStatus, p).status == "assigned"}
                              == set(tasks), what="every task assigned")
            # settle: each dispatcher's next Metrics message, stamped after the last status
            last = max(decode(TaskStatus, p).header.stamp
                       for _, p in statuses.wait_for(lambda _: True))

            def settled(items: list[Any]) -> dict[str, Metrics]:
                out = {}
                for _, p in items:
                    m = decode(Metrics, p)
                    if m.header.stamp > last:
                        out[m.dispatcher_id] = m
                return out

            fresh = settled(metrics.wait_for(lambda it: set(settled(it)) == set(ids),
                                             what="a later Metrics message from each"))
            got_routes = [decode(Route, p) for _, p in routes.wait_for(lambda _: True)]
            got_statuses = [decode(TaskStatus, p) for _, p in statuses.wait_for(lambda _: True)]
            one_idle_truck_two_unnamed_tasks(bus, statuses, routes, ids)

        got_routes = [r for r in got_routes if r.task_id in tasks]
        got_statuses = [s for s in got_statuses if s.task_id in tasks]
        assert len(got_routes) == 2 * len(tasks), [(r.route_id, r.header.sender)
                                                   for r in got_routes]
        assert sorted(r.route_id for r in got_routes) == sorted(
            f"{tid}.{leg}" for tid in tasks for leg in ("to_origin", "haul"))
        assert all(r.revision == 1 for r in got_routes)
        for r in got_routes:
            assert r.truck_id == tasks[r.task_id or ""]
            assert r.header.sender == owner[r.task_id or ""], r
        senders: dict[str, set[str]] = {}
        for s in got_statuses:
            senders.setdefault(s.task_id, set()).add(s.header.sender)
        assert senders == {tid: {owner[tid]} for tid in tasks}
        assert {s.header.sender for s in got_statuses} == set(ids)
        for d in ids:
            mine = sum(owner[tid] == d for tid in tasks)
            assert fresh[d].routes_published == 2 * mine, fresh[d]
            assert fresh[d].requests.get("task:accepted", 0) == mine, fresh[d]
        # and the oracle for one route of each dispatcher
        for d in ids:
            tid = next(t for t in tasks if owner[t] == d)
            i = list(tasks).index(tid)
            haul = next(r for r in got_routes if r.route_id == f"{tid}.haul")
            assert_route_matches(haul, oracle(site, locations[i % 3],
                                              "crusher" if i % 2 else "dump-1", "loaded"))
    finally:
        codes = [p.stop() for p in procs]
    assert codes == [0] * len(procs), [p.stderr() for p in procs]


# -- 6. kill -9 and a restart on the same store -------------------------------------------
def test_kill_9_then_a_restart_on_the_same_store_resumes_the_task(tmp_path: Path) -> None:
    data, port = tmp_path / "data", pick_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    wait_s = 30.0  # a cold start of a busy machine

    def serve(name: str) -> CliProcess:
        sp = CliProcess(["serve", "--listen", endpoint], tmp_path / f"{name}.stderr",
                        data_dir=data)
        assert sp.wait_line("serving", START_S) is not None, sp.stderr()
        return sp

    first = serve("first")
    bus = ZenohBus(client_config([endpoint]))
    try:
        statuses, routes = Collector(), Collector()
        bus.subscribe(KEYS.task_status("t1"), statuses.on_put)
        bus.subscribe(KEYS.truck_route("truck-1"), routes.on_put)
        bus.token(KEYS.alive_truck("truck-1"))
        settle(bus, probe="test/settle/restart")
        x, y, z = builtin_site("demo").terrain.world(
            *builtin_site("demo").terrain.cell_of_location("park"))
        bus.put(KEYS.truck_state("truck-1"), encode(TruckState(
            header=Header(sender="truck-1", seq=1, stamp=datetime.now(UTC)),
            truck_id="truck-1", x=x, y=y, z=z)))
        task = encode(HaulTask(task_id="t1", origin=Point(location="shovel-1"),
                               destination=Point(location="crusher"), truck_id="truck-1"))
        bus.put(KEYS.task("t1"), task)

        def states(items: list[Any]) -> list[str]:
            return [decode(TaskStatus, p).status for _, p in items]

        statuses.wait_for(lambda i: "assigned" in states(i), wait_s, "t1 assigned")
        routes.wait_for(lambda i: len(i) == 2, wait_s, "the two legs")
        first.proc.kill()  # kill -9: no shutdown of any kind
        assert first.stop(timeout=wait_s) == -signal.SIGKILL

        second = serve("second")  # same port, same store; the client reconnects by itself
        try:
            statuses.wait_for(lambda i: states(i).count("assigned") >= 2, wait_s,
                              "the task taken up again")
            items = routes.wait_for(lambda i: len(i) == 4, wait_s, "its routes again")
            before = [decode(Route, p) for _, p in items[:2]]
            after = [decode(Route, p) for _, p in items[2:]]
            assert [r.model_dump(exclude={"header", "epoch"}) for r in after] == \
                [r.model_dump(exclude={"header", "epoch"}) for r in before]
            # the same routes and revisions, under the epoch of the restart's claim
            assert [(r.epoch, q.epoch) for r, q in zip(before, after, strict=True)] == \
                [(1, 2), (1, 2)]
            got = one_reply(bus.get(KEYS.task_status("t1"), b"", timeout_s=GET_S))
            assert got.ok and decode(TaskStatus, got.payload).status == "assigned"
            bus.put(KEYS.task("t1"), task)  # the same task id again: not planned again
            statuses.wait_for(lambda i: states(i).count("assigned") >= 3, wait_s, "the repeat")
            assert len(routes.items) == 4
        finally:
            assert second.stop() == 0, second.stderr()
    finally:
        bus.close()
