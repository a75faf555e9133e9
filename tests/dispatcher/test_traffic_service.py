"""Clearances through the dispatcher (issue 15, first step): truck states in, clearances out.

The demo site with ``[traffic]`` on, the real dispatcher on an in-memory bus, two
trucks given the same leg (park to shovel-1). When the first reports itself a
stretch down the road, the second's clearance ends at least the following
distance behind the first one's rear (measured along the route they share,
the test's own arithmetic); when the first leaves the road (at its station),
the second's clearance grows past where the first stood.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from dispatcher.protocol import (
    Clearance,
    HaulTask,
    Header,
    Keys,
    Point,
    Route,
    TruckState,
    decode,
)
from dispatcher.server import in_process
from dispatcher.site import Site, builtin_site
from dispatcher.traffic import TrafficManager, TrafficMap, TrafficRules
from fleet_sim.link import BusLink, Incoming, RouteIn
from fleet_sim.model import EPOCH
from planner.answer import road_graph_of

WAIT_S = 60.0  # generous: a cold compile on a busy machine
RULES = TrafficRules(following_m=50.0, truck_length_m=15.0, horizon_m=400.0)
SITE: Site = dataclasses.replace(builtin_site("demo"), traffic=RULES)
KEYS = Keys("mine", SITE.name)


class Clearances:
    def __init__(self) -> None:
        self.latest: dict[str, Clearance] = {}
        self.cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        c = decode(Clearance, payload)
        with self.cond:
            self.latest[c.truck_id] = c
            self.cond.notify_all()

    def wait(self, truck: str, ok: object, what: str) -> Clearance:
        with self.cond:
            if not self.cond.wait_for(lambda: truck in self.latest and ok(self.latest[truck]),
                                      timeout=WAIT_S):
                pytest.fail(f"no clearance for {truck} {what}: {self.latest.get(truck)}")
            return self.latest[truck]


@pytest.fixture()
def shift() -> Iterator[tuple[BusLink, Clearances, dict[str, Route]]]:
    got: queue.Queue[Incoming] = queue.Queue()
    clearances = Clearances()
    with in_process(SITE) as bus:
        handle = bus.subscribe(KEYS.truck_clearances_all(), clearances)
        link = BusLink(bus, KEYS, periodic_states=False)
        link.start(["truck-1", "truck-2"], got.put)
        x, y, z = SITE.terrain.world(*SITE.terrain.cell_of_location("park"))
        for seq, tid in enumerate(("truck-1", "truck-2"), 1):
            link.publish_state(TruckState(header=Header(sender=tid, seq=seq, stamp=EPOCH),
                                          truck_id=tid, x=x, y=y, z=z))
            link.send_task(HaulTask(task_id=f"t-{tid}", origin=Point(location="shovel-1"),
                                    destination=Point(location="crusher"), truck_id=tid,
                                    payload_t=220.0))
        routes: dict[str, Route] = {}
        while len(routes) < 2:
            m = got.get(timeout=WAIT_S)
            if isinstance(m, RouteIn) and m.route.leg == "to_origin":
                routes[m.route.truck_id or ""] = m.route
        yield link, clearances, routes
        handle.close()
        link.close()


def state(tid: str, route: Route, s: float, seq: int, status: str = "to_origin") -> TruckState:
    pts = np.asarray(route.waypoints)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    x, y, z = (float(np.interp(s, cum, pts[:, k])) for k in range(3))
    return TruckState(header=Header(sender=tid, seq=seq, stamp=EPOCH), truck_id=tid, x=x, y=y,
                      z=z, status=status, task_id=f"t-{tid}",  # type: ignore[arg-type]
                      route_id=route.route_id, revision=route.revision, distance_m=s)


def test_a_follower_is_cleared_to_the_following_distance_behind_the_leader(
        shift: tuple[BusLink, Clearances, dict[str, Route]]) -> None:
    link, clearances, routes = shift
    r1, r2 = routes["truck-1"], routes["truck-2"]
    assert r1.waypoints == r2.waypoints  # the same leg: one road, one lane
    # a place for the leader well inside a lane of the route
    tmap = TrafficMap(road_graph_of(SITE.terrain, SITE.profile("loaded")), SITE.terrain.roads)
    lane = next(s for s in tmap.itinerary(np.asarray(r1.waypoints))
                if s.resource and s.resource[0] == "lane" and s.s1 - s.s0 > 150.0)
    lead = lane.s0 + 120.0
    link.publish_state(state("truck-1", r1, lead, seq=10))
    clearances.wait("truck-1", lambda c: c.until_m > lead, "past where it stands")
    link.publish_state(state("truck-2", r2, 0.0, seq=11))
    c2 = clearances.wait("truck-2", lambda c: c.route_id == r2.route_id, "after its state")
    assert c2.until_m <= lead - RULES.truck_length_m - RULES.following_m + 1e-6
    assert c2.until_m >= lead - RULES.truck_length_m - RULES.following_m - 10.0  # not far off
    # the stop point is on the route, where the clearance ends
    pts = np.asarray(r2.waypoints)
    assert min(np.hypot(*(pts[:, :2] - c2.stop[:2]).T)) < 6.0
    # the leader reaches its station and leaves the road: the follower may go on
    link.publish_state(state("truck-1", r1, lead, seq=12, status="queued"))
    clearances.wait("truck-2", lambda c: c.until_m > lead, "once the leader left the road")


def test_a_cycle_of_waits_is_said_on_the_clearances_of_its_trucks(
        shift: tuple[BusLink, Clearances, dict[str, Route]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the manager finds a cycle of waits (it cannot on the demo's tree of roads: the
    finding is forced here), the clearances of the trucks on it name the cycle."""
    link, clearances, routes = shift
    monkeypatch.setattr(TrafficManager, "deadlocked", lambda self: ["truck-1", "truck-2"])
    link.publish_state(state("truck-1", routes["truck-1"], 0.0, seq=20))
    c = clearances.wait("truck-1", lambda c: bool(c.deadlock), "naming the cycle")
    assert c.deadlock == ("truck-1", "truck-2")
