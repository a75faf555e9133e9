"""``pitdispatch task``, ``terrain`` and ``trucks`` against a real ``serve`` over Zenoh.

One ``pitdispatch serve`` child (its embedded router on a free loopback port,
the demo site) for the module; each command runs as ``pitdispatch ...`` in a
child process of its own, as an operator runs it, and the test plays the
trucks on a Zenoh client session of its own: it reports states, and answers
the routes it is sent with the states and trip reports of a truck driving
them. The oracles: the messages the dispatcher publishes on the bus (read by
the test's session) and the planner run here on the edited terrain.
"""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from cli_child import CliProcess

from dispatcher.protocol import (
    Header,
    Keys,
    Route,
    TaskStatus,
    TerrainUpdate,
    TripReport,
    TruckState,
    decode,
    encode,
)
from dispatcher.site import builtin_site
from dispatcher.terrain_edit import apply_update
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

KEYS = Keys()
SITE = builtin_site("demo")
START_S = 120.0  # a cold numba compile on a busy machine
WAIT_S = 60.0


def pitdispatch(endpoint: str, *args: str,
                timeout: float = WAIT_S) -> subprocess.CompletedProcess[str]:
    """``pitdispatch ARGS --connect ENDPOINT`` as a child; its exit status and output."""
    return subprocess.run([sys.executable, "-m", "dispatcher.cli", *args, "--connect", endpoint,
                           "--timeout", "30"], capture_output=True, text=True,
                          timeout=timeout + 30, check=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("console")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    serve = CliProcess(["serve", "--listen", endpoint, "--workers", "0", "--site", "demo",
                        "--metrics-port", "0"], tmp / "serve.stderr")
    try:
        assert serve.wait_line("serving", START_S), (serve.lines, serve.stderr())
        yield endpoint
    finally:
        assert serve.stop() == 0, serve.stderr()


class Trucks:
    """The test's trucks: a Zenoh session that reports for them and hears their routes."""

    def __init__(self, endpoint: str) -> None:
        self.bus = ZenohBus(client_config([endpoint]))
        self.routes: queue.Queue[Route] = queue.Queue()
        self.statuses: list[TaskStatus] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._tokens = []
        self._subs = [self.bus.subscribe(KEYS.truck_routes_all(),
                                         lambda k, p: self.routes.put(decode(Route, p))),
                      self.bus.subscribe(KEYS.task_status_all(), self._on_status)]

    def _on_status(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.statuses.append(decode(TaskStatus, payload))

    def header(self, truck_id: str) -> Header:
        self._seq += 1
        return Header(sender=truck_id, seq=self._seq, stamp=datetime.now(UTC))

    def online(self, truck_id: str, at: str) -> None:
        self._tokens.append(self.bus.token(KEYS.alive_truck(truck_id)))
        self.report(truck_id, SITE.terrain.world(*SITE.terrain.locations[at]))

    def report(self, truck_id: str, xyz: tuple[float, float, float], status: str = "idle",
               **fields: Any) -> None:
        x, y, z = xyz
        self.bus.put(KEYS.truck_state(truck_id), encode(TruckState(
            header=self.header(truck_id), truck_id=truck_id, x=x, y=y, z=z,
            status=status, **fields)))  # type: ignore[arg-type]

    def route(self, pred: Callable[[Route], bool], what: str) -> Route:
        """The next route received matching ``pred`` (others are dropped)."""
        deadline = WAIT_S
        while True:
            try:
                r = self.routes.get(timeout=deadline)
            except queue.Empty:
                raise AssertionError(f"no route: {what}") from None
            if pred(r):
                return r

    def drive(self, route: Route, *, loaded: bool) -> None:
        """Drive ``route`` to its end: a state on it, then its trip report."""
        assert route.truck_id is not None
        status = "hauling" if loaded else "to_origin"
        self.report(route.truck_id, route.waypoints[0], status, task_id=route.task_id,
                    route_id=route.route_id, revision=route.revision, loaded=loaded)
        self.bus.put(KEYS.truck_trip(route.truck_id), encode(TripReport(
            header=self.header(route.truck_id), truck_id=route.truck_id,
            route_id=route.route_id, revision=route.revision, task_id=route.task_id,
            leg=route.leg, loaded=loaded, planned_eta_s=route.eta_s,
            travel_time_s=route.eta_s, length_m=route.length_m)))

    def close(self) -> None:
        for h in [*self._subs, *self._tokens]:
            h.close()
        self.bus.close()


@pytest.fixture
def trucks(served: str) -> Iterator[Trucks]:
    t = Trucks(served)
    yield t
    t.close()


def test_submit_wait_follows_a_task_to_done(served: str, trucks: Trucks,
                                            tmp_path: Path) -> None:
    trucks.online("truck-1", "park")
    wait = CliProcess(["task", "submit", "--origin", "shovel-1", "--destination", "crusher",
                       "--truck", "truck-1", "--id", "w1", "--wait", "--connect", served,
                       "--timeout", "30"], tmp_path / "submit.stderr")
    try:
        assert wait.wait_line("w1", WAIT_S) == "w1", (wait.lines, wait.stderr())
        to_origin = trucks.route(lambda r: r.route_id == "w1.to_origin", "w1's first leg")
        haul = trucks.route(lambda r: r.route_id == "w1.haul", "w1's haul")
        trucks.drive(to_origin, loaded=False)
        trucks.drive(haul, loaded=True)
        trucks.report("truck-1", haul.waypoints[-1], "dumping", task_id="w1", loaded=True)
        trucks.report("truck-1", haul.waypoints[-1], "idle", last_task="w1")
        assert wait.wait_line("w1 done", WAIT_S), (wait.lines, wait.stderr())
        assert wait.proc.wait(timeout=WAIT_S) == 0, wait.stderr()
    finally:
        wait.stop()
    seen = [line.split()[1] for line in wait.lines if line.startswith("w1 ")]
    assert seen[0] in ("accepted", "planned", "assigned") and seen[-1] == "done"
    assert "in_progress" in seen
    # the status, and the task in the list, as the dispatcher has them now
    got = pitdispatch(served, "task", "status", "w1", "--json")
    assert got.returncode == 0, got.stderr
    status = TaskStatus.model_validate_json(got.stdout)
    assert (status.status, status.truck_id) == ("done", "truck-1")
    listed = pitdispatch(served, "task", "list", "--status", "done", "--json")
    assert listed.returncode == 0, listed.stderr
    assert "w1" in [t["task_id"] for t in json.loads(listed.stdout)]


def test_cancel_stops_the_truck_and_a_finished_or_unknown_task_is_refused(
        served: str, trucks: Trucks) -> None:
    trucks.online("truck-2", "park")
    submitted = pitdispatch(served, "task", "submit", "--origin", "shovel-2", "--destination",
                            "dump-1", "--truck", "truck-2", "--id", "c1")
    assert submitted.returncode == 0, submitted.stderr
    assert submitted.stdout.splitlines()[0] == "c1"
    leg = trucks.route(lambda r: r.route_id == "c1.to_origin", "c1's first leg")
    trucks.report("truck-2", leg.waypoints[len(leg.waypoints) // 2], "to_origin",
                  task_id="c1", route_id=leg.route_id, revision=leg.revision)
    cancelled = pitdispatch(served, "task", "cancel", "c1", "--reason", "shovel down")
    assert cancelled.returncode == 0, cancelled.stderr
    assert cancelled.stdout.startswith("c1 failed") and "cancelled" in cancelled.stdout
    assert "shovel down" in cancelled.stdout
    stop = trucks.route(lambda r: r.route_id == "c1.to_origin" and r.revision > 1,
                        "the cancelled revision")
    assert stop.cancelled is True and len(stop.waypoints) == 1
    again = pitdispatch(served, "task", "cancel", "c1")
    assert again.returncode == 1 and "error [conflict]" in again.stderr, again.stderr
    unknown = pitdispatch(served, "task", "status", "no-such-task")
    assert unknown.returncode == 1 and "error [unknown_task]" in unknown.stderr
    assert unknown.stderr.count("\n") == 1  # one line, no traceback


def test_trucks_lists_every_truck_of_the_site(served: str, trucks: Trucks) -> None:
    trucks.online("truck-5", "crusher")
    x, y, _ = SITE.terrain.world(*SITE.terrain.locations["crusher"])

    def truck5() -> dict[str, Any]:
        got = pitdispatch(served, "trucks", "--json")
        assert got.returncode == 0, got.stderr
        return {t["truck_id"]: t for t in json.loads(got.stdout)}

    listed = truck5()
    for _ in range(20):  # the state may still be on its way: ask again (bounded)
        if listed["truck-5"].get("x") == pytest.approx(x):
            break
        listed = truck5()
    assert sorted(listed) == sorted(t.truck_id for t in SITE.fleet)
    assert listed["truck-5"]["alive"] is True and listed["truck-5"]["status"] == "idle"
    assert (listed["truck-5"]["x"], listed["truck-5"]["y"]) == pytest.approx((x, y))
    text = pitdispatch(served, "trucks")
    assert text.returncode == 0 and any(line.startswith("truck-5 idle at ")
                                        for line in text.stdout.splitlines()), text.stdout


def test_terrain_close_reroutes_the_truck_across_it_and_history_lists_the_edits(
        served: str, trucks: Trucks) -> None:
    trucks.online("truck-3", "park")
    submitted = pitdispatch(served, "task", "submit", "--origin", "crusher", "--destination",
                            "shovel-1", "--truck", "truck-3", "--id", "r1")
    assert submitted.returncode == 0, submitted.stderr
    haul = trucks.route(lambda r: r.route_id == "r1.haul", "r1's haul")
    mid = haul.waypoints[len(haul.waypoints) // 2]
    closed = pitdispatch(served, "terrain", "close", "--circle", f"{mid[0]},{mid[1]},6",
                         "--id", "blast-1", "--json")
    assert closed.returncode == 0, closed.stderr
    edit = json.loads(closed.stdout)
    (outcome,) = edit["outcomes"]
    assert outcome["outcome"] == "applied" and "truck-3" in outcome["rerouted"]
    # the version is the one this process computes from the same update
    history = pitdispatch(served, "terrain", "history", "--json")
    assert history.returncode == 0, history.stderr
    entries = json.loads(history.stdout)["entries"]
    blast = next(e for e in entries if e["update"]["update_id"] == "blast-1")
    update = TerrainUpdate.model_validate(blast["update"])
    before = next((e for e in entries if e["version_after"] == blast["version_before"]), None)
    if before is None:  # the first edit of this dispatcher
        assert blast["version_before"] == SITE.terrain.version
        assert apply_update(SITE.terrain, update).terrain.version == outcome["version_after"]
    rerouted = trucks.route(lambda r: r.route_id == "r1.haul" and r.revision == 2,
                            "r1's haul around the closure")
    assert rerouted.terrain_version == outcome["version_after"]
    reopened = pitdispatch(served, "terrain", "open", "--circle", f"{mid[0]},{mid[1]},6")
    assert reopened.returncode == 0, reopened.stderr
    assert reopened.stdout.startswith("terrain ") and "cells changed" in reopened.stdout
    bad = pitdispatch(served, "terrain", "close", "--polygon", "1,1", "2,2")
    assert bad.returncode == 1 and "error [bad_request]" in bad.stderr, bad.stderr
    off = pitdispatch(served, "terrain", "raise", "--by", "2", "--circle=-5000,-5000,3")
    assert off.returncode == 1 and "error [out_of_bounds]" in off.stderr, off.stderr


def test_no_dispatcher_answering_is_a_timeout(free_port: Callable[[], int]) -> None:
    from dispatcher.transport.zenoh_bus import router_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ZenohBus(router_config([endpoint])):  # a router, and no dispatcher behind it
        got = subprocess.run([sys.executable, "-m", "dispatcher.cli", "task", "status", "t1",
                              "--connect", endpoint, "--timeout", "1"], capture_output=True,
                             text=True, timeout=WAIT_S, check=False)
    assert got.returncode == 1 and "error [timeout]" in got.stderr, got.stderr
    assert got.stderr.count("\n") == 1
