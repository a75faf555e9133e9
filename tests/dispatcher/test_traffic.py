"""The traffic manager (issue 15, first step): clearances on lanes, single lanes and junctions.

Two small sites of the tests' own on flat ground, loading zones A (west) and
C (north), a dump B (east): ``ONE`` has a two-lane road from A to a junction
J1, a single-lane ramp from J1 to J2, a two-lane road on to B and a two-lane
spur from J1 to C; ``TWO`` has two single-lane ramps with a two-lane road
between them and the spur to C from the middle. The road graph is the
product's (:func:`planner.road_graph.road_graph`); the routes are the tests'
own polylines along the centrelines; the invariants are checked every step of
a small kinematic stepper with the tests' own geometry (which road a point is
on, its heading, distances), never the manager's spans:

- never two trucks heading opposite ways on a single lane's interior;
- never two trucks heading the same way on one road closer than the
  following distance;
- never two trucks inside one junction's circle;
- no truck beyond its clearance, no clearance taken back;
- every truck completes its cycles (no deadlock), over many seeds.
"""

from __future__ import annotations

import functools
import itertools
import math
import random
from collections import Counter
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import pytest
from numpy.typing import NDArray

from dispatcher.traffic import Span, TrafficManager, TrafficMap, TrafficRules
from planner import Terrain, VehicleProfile
from planner.road_graph import road_graph
from planner.roads import FreeZone, Road, RoadLayer

Y = 160.0  # every east-west road runs along y = 160
FOLLOWING = 50.0
TERRAIN = Terrain(np.zeros((80, 200)), cell_x=4.0, cell_y=4.0)
XY = tuple[float, float]


def polyline(*corners: XY, step: float = 5.0) -> NDArray[np.float64]:
    """Points every ``step`` metres or less along straight pieces between ``corners``, z 0."""
    out = [corners[0]]
    for (x0, y0), (x1, y1) in itertools.pairwise(corners):
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / step))
        out += [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n) for k in range(1, n + 1)]
    return np.array([(x, y, 0.0) for x, y in out])


def box(x0: float, y0: float, x1: float, y1: float) -> tuple[XY, ...]:
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


@dataclass(frozen=True)
class Network:
    """A stress site: straight roads between zones, and the tests' own reading of it."""

    roads: tuple[Road, ...]
    zones: dict[str, tuple[XY, tuple[XY, ...]]]  # name -> (where trucks stop, polygon)
    via: dict[frozenset[str], XY]  # the corner a way between two zones turns at, if any
    plans: tuple[tuple[tuple[str, str, bool], ...], ...]  # each truck's cycle of legs

    @functools.cached_property
    def layer(self) -> RoadLayer:
        return RoadLayer(roads=self.roads, zones=tuple(
            FreeZone(name, poly) for name, (_, poly) in self.zones.items()))

    @functools.cached_property
    def tmap(self) -> TrafficMap:
        return TrafficMap(road_graph(TERRAIN, self.layer, [VehicleProfile()]), self.layer)

    @functools.cached_property
    def junctions(self) -> tuple[XY, ...]:
        """Road ends shared by two roads or more (the tests' own count)."""
        ends = Counter(p for r in self.roads for p in (r.points[0], r.points[-1]))
        return tuple(p for p, n in ends.items() if n >= 2)

    def route(self, a: str, b: str) -> NDArray[np.float64]:
        """The centreline way from zone ``a`` to zone ``b``."""
        corner = self.via.get(frozenset((a, b)))
        ends = (self.zones[a][0], self.zones[b][0])
        return polyline(ends[0], corner, ends[1]) if corner else polyline(*ends)

    def road_of(self, x: float, y: float) -> Road | None:
        """The road whose interior (15 m clear of its ends) the point is on, or None."""
        for r in self.roads:
            (x0, y0), (x1, y1) = r.points[0], r.points[-1]
            length = math.hypot(x1 - x0, y1 - y0)
            t = ((x - x0) * (x1 - x0) + (y - y0) * (y1 - y0)) / length
            across = abs((x - x0) * (y1 - y0) - (y - y0) * (x1 - x0)) / length
            if 15.0 < t < length - 15.0 and across <= r.width_m / 2 + 1.0:
                return r
        return None


J1, J2 = (300.0, Y), (500.0, Y)
ONE = Network(  # one single-lane ramp J1-J2, a spur from J1 to C
    roads=(Road("west", ((60.0, Y), J1), width_m=20.0, lanes=2),
           Road("ramp", (J1, J2), width_m=12.0, lanes=1),
           Road("east", (J2, (740.0, Y)), width_m=20.0, lanes=2),
           Road("spur", (J1, (300.0, 290.0)), width_m=20.0, lanes=2)),
    zones={"A": ((30.0, Y), box(0.0, 120.0, 70.0, 200.0)),
           "B": ((770.0, Y), box(730.0, 120.0, 796.0, 200.0)),
           "C": ((300.0, 305.0), box(250.0, 280.0, 350.0, 316.0))},
    via={frozenset("AC"): J1, frozenset("CB"): J1},
    plans=((("A", "B", True), ("B", "A", False)), (("C", "B", True), ("B", "C", False)),
           (("A", "C", True), ("C", "A", False))))
K1, K2, K3, K4 = (200.0, Y), (320.0, Y), (480.0, Y), (600.0, Y)
TWO = Network(  # two single lanes K1-K2 and K3-K4, a two-lane road between, a spur at K2
    roads=(Road("west", ((60.0, Y), K1), width_m=20.0, lanes=2),
           Road("ramp-1", (K1, K2), width_m=12.0, lanes=1),
           Road("middle", (K2, K3), width_m=20.0, lanes=2),
           Road("ramp-2", (K3, K4), width_m=12.0, lanes=1),
           Road("east", (K4, (740.0, Y)), width_m=20.0, lanes=2),
           Road("spur", (K2, (320.0, 290.0)), width_m=20.0, lanes=2)),
    zones={"A": ((30.0, Y), box(0.0, 120.0, 70.0, 200.0)),
           "B": ((770.0, Y), box(730.0, 120.0, 796.0, 200.0)),
           "C": ((320.0, 305.0), box(270.0, 280.0, 370.0, 316.0))},
    via={frozenset("AC"): K2, frozenset("CB"): K2},
    plans=((("A", "B", True), ("B", "A", False)), (("C", "B", True), ("B", "C", False)),
           (("C", "A", True), ("A", "C", False))))
TMAP, route = ONE.tmap, ONE.route


def resources(spans: list[Span]) -> list[tuple[object, int]]:
    return [(s.resource, s.direction) for s in spans]


# -- the map ----------------------------------------------------------------------------

def test_a_route_is_cut_into_zone_lane_junction_single_lane_spans() -> None:
    spans = TMAP.itinerary(route("A", "B"))
    kinds = [s.resource[0] if s.resource else None for s in spans]
    assert kinds == [None, "lane", "junction", "single", "junction", "lane", None]
    assert spans[0].s0 == 0.0 and all(a.s1 == b.s0 for a, b in itertools.pairwise(spans))
    assert spans[-1].s1 == pytest.approx(740.0)
    ramp = spans[3]
    assert ramp.resource == ("single", "ramp:0") and ramp.direction == 1
    back = TMAP.itinerary(route("B", "A"))
    assert [r for r, _ in resources(back)] == [
        None, ("lane", "east:0", -1), spans[4].resource, ("single", "ramp:0"),
        spans[2].resource, ("lane", "west:0", -1), None]
    assert back[3].direction == -1
    # the junction's circle is the widest road's half width plus the margin (10 + 5 m)
    assert spans[2].s1 - spans[2].s0 == pytest.approx(30.0)


# -- rules, one at a time ---------------------------------------------------------------

def manager(loaded_priority_s: float = 60.0) -> TrafficManager:
    return TrafficManager(TrafficRules(following_m=FOLLOWING, truck_length_m=15.0,
                                       horizon_m=800.0, loaded_priority_s=loaded_priority_s))


def test_a_single_lane_goes_to_one_direction_and_its_holder_is_cleared_through() -> None:
    m = manager()
    east, west = TMAP.itinerary(route("A", "B")), TMAP.itinerary(route("B", "A"))
    m.assign("e", "e1", east)
    m.assign("w", "w1", west)
    c = m.grant(0.0)
    # e came first (same time, lower name): through J1, the ramp and J2 to room beyond
    j2_end = east[4].s1
    assert c["e"].until_s >= j2_end + 15.0 + FOLLOWING
    assert ("single", "ramp:0") in c["e"].holds
    # w stops where its group starts (J2's circle), waiting for the ramp
    assert c["w"].until_s == pytest.approx(west[2].s0)
    assert c["w"].waiting_for is not None
    # e drives through; once its rear has left J1 and the ramp, w still waits for J2...
    m.advance("e", east[3].s1 + 15.0 + 1.0)
    assert ("single", "ramp:0") not in m.clearance("e").holds
    assert m.grant(1.0)["w"].until_s == pytest.approx(west[2].s0)
    # ... and gets the group once e is out of J2 with its rear
    m.advance("e", c["e"].until_s)
    cw = m.grant(2.0)["w"]
    assert cw.until_s > west[4].s1 and ("single", "ramp:0") in cw.holds


def test_a_loaded_truck_waits_less_for_a_single_lane() -> None:
    m = manager()
    west, from_c = TMAP.itinerary(route("B", "A")), TMAP.itinerary(route("C", "B"))
    m.assign("x", "x1", TMAP.itinerary(route("A", "B")))
    m.grant(0.0)  # x holds J1, the ramp and J2 eastbound
    m.assign("empty", "w1", west)
    assert m.grant(10.0)["empty"].waiting_for is not None  # waits from t = 10
    m.assign("loaded", "l1", from_c, loaded=True)
    assert m.grant(50.0)["loaded"].waiting_for is not None  # from 50, counted as -10
    m.remove("x")  # gone: the ramp is free, for one direction at a time
    c = m.grant(60.0)
    ramp = ("single", "ramp:0")
    assert ramp in c["loaded"].holds and c["loaded"].until_s > from_c[-2].s0
    assert ramp not in c["empty"].holds and c["empty"].waiting_for is not None
    # without the priority the empty truck, waiting longer, goes first
    m = manager(loaded_priority_s=0.0)
    m.assign("x", "x1", TMAP.itinerary(route("A", "B")))
    m.grant(0.0)
    m.assign("empty", "w1", west)
    m.grant(10.0)
    m.assign("loaded", "l1", from_c, loaded=True)
    m.grant(50.0)
    m.remove("x")
    c = m.grant(60.0)
    assert ramp in c["empty"].holds and ramp not in c["loaded"].holds


def test_trucks_on_one_lane_keep_the_following_distance() -> None:
    m = manager()
    r = TMAP.itinerary(route("A", "C"))
    m.assign("lead", "l", r)
    m.grant(0.0)
    m.advance("lead", 100.0)
    m.assign("next", "n", r)
    c = m.grant(1.0)
    lead_rear = 100.0 - 15.0
    assert c["next"].until_s == pytest.approx(lead_rear - FOLLOWING, abs=0.5)
    assert c["next"].until_s <= lead_rear - FOLLOWING + 1e-6


def test_a_junction_is_held_by_one_truck_at_a_time() -> None:
    m = manager()
    ac, cb = TMAP.itinerary(route("A", "C")), TMAP.itinerary(route("C", "B"))
    m.assign("ac", "1", ac)
    m.advance("ac", 0.0)
    m.grant(0.0)
    j1 = next(s.resource for s in ac if s.resource and s.resource[0] == "junction")
    assert j1 in m.clearance("ac").holds
    m.assign("cb", "2", cb)
    c = m.grant(1.0)
    assert j1 not in c["cb"].holds
    assert c["cb"].until_s <= next(s.s0 for s in cb if s.resource == j1) + 1e-9


def test_driving_beyond_the_clearance_is_refused() -> None:
    m = manager()
    m.assign("t", "r", TMAP.itinerary(route("A", "B")))
    until = m.grant(0.0)["t"].until_s
    with pytest.raises(ValueError, match="beyond its clearance"):
        m.advance("t", until + 1.0)
    assert TrafficRules().following_m == 50.0
    with pytest.raises(ValueError, match="following_m"):
        TrafficRules(following_m=0.0)


# -- the stress site ----------------------------------------------------------------------

@dataclass
class SimTruck:
    truck_id: str
    legs: list[tuple[str, str, bool]]  # (from zone, to zone, loaded)
    leg: int = 0
    s: float = 0.0
    points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((1, 3)))
    cum: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1))
    dwell_until: float = 0.0
    driving: bool = False
    legs_done: int = 0
    last_until: float = 0.0

    def xy(self) -> tuple[float, float]:
        return (float(np.interp(self.s, self.cum, self.points[:, 0])),
                float(np.interp(self.s, self.cum, self.points[:, 1])))

    def heading(self) -> tuple[float, float]:
        k = int(np.clip(np.searchsorted(self.cum, self.s + 1e-9) - 1, 0, len(self.cum) - 2))
        d = self.points[k + 1, :2] - self.points[k, :2]
        n = float(np.hypot(*d)) or 1.0
        return float(d[0] / n), float(d[1] / n)


def check_invariants(net: Network, trucks: list[SimTruck], m: TrafficManager,
                     now: float) -> None:
    on_road = [(t, net.road_of(*t.xy())) for t in trucks if t.driving]
    for i, (a, ra) in enumerate(on_road):
        for b, rb in on_road[i + 1:]:
            if ra is None or ra is not rb:
                continue
            ha, hb = a.heading(), b.heading()
            same = ha[0] * hb[0] + ha[1] * hb[1] > 0
            if ra.lanes == 1:
                assert same, f"t={now}: {a.truck_id} and {b.truck_id} face each other on {ra.name}"
            if same:
                d = math.dist(a.xy(), b.xy())
                assert d >= FOLLOWING - 1e-6, (
                    f"t={now}: {a.truck_id} and {b.truck_id} {d:.1f} m apart on {ra.name}")
    for j in net.junctions:
        inside = [t.truck_id for t in trucks if t.driving and math.dist(t.xy(), j) <= 10.0]
        assert len(inside) <= 1, f"t={now}: {inside} in the junction at {j}"
    assert m.deadlocked() == [], f"t={now}: a cycle of waits"


def run_shift(net: Network, seed: int, n_trucks: int, cycles: int, dt: float = 2.0,
              max_s: float = 4 * 3600.0) -> float:
    """Drive ``n_trucks`` through ``cycles`` cycles each; the time it took (fails on a
    broken invariant or when the shift does not finish by ``max_s``)."""
    rng = random.Random(seed)
    m = manager()
    trucks = [SimTruck(f"t{k}", list(rng.choice(net.plans)), dwell_until=rng.uniform(0, 90))
              for k in range(n_trucks)]
    now = 0.0
    while now <= max_s:
        for t in trucks:
            if not t.driving:
                if now >= t.dwell_until and t.legs_done < 2 * cycles:
                    a, b, loaded = t.legs[t.leg % 2]
                    t.points = net.route(a, b)
                    t.cum = np.concatenate([[0.0], np.cumsum(
                        np.linalg.norm(np.diff(t.points, axis=0), axis=1))])
                    t.s, t.last_until, t.driving = 0.0, 0.0, True
                    m.assign(t.truck_id, f"{t.truck_id}.{t.legs_done}", net.tmap.itinerary(
                        t.points), loaded=loaded)
                continue
            until = m.clearance(t.truck_id).until_s
            assert until >= t.s - 1e-9, f"{t.truck_id}'s clearance fell behind it"
            speed = 8.0 if t.legs[t.leg % 2][2] else 12.0
            s = min(t.s + speed * dt, until)
            if s > t.s:
                t.s = s
                m.advance(t.truck_id, s)
            if t.s >= t.cum[-1] - 1e-9:
                m.remove(t.truck_id)
                t.driving, t.legs_done, t.leg = False, t.legs_done + 1, t.leg + 1
                t.dwell_until = now + rng.uniform(30.0, 90.0)
        for tid, c in m.grant(now).items():
            t = next(x for x in trucks if x.truck_id == tid)
            assert c.until_s >= t.last_until - 1e-9, f"{tid}'s clearance was taken back"
            t.last_until = c.until_s
        check_invariants(net, trucks, m, now)
        if all(t.legs_done >= 2 * cycles for t in trucks):
            return now
        now += dt
    stuck = {t.truck_id: (round(t.s), m.clearance(t.truck_id)) for t in trucks if t.driving}
    raise AssertionError(f"seed {seed}: the shift did not finish in {max_s} s: {stuck}")


@pytest.mark.parametrize(("net", "seed"), [
    *(pytest.param(ONE, s, id=f"one-ramp-{s}") for s in range(6)),
    *(pytest.param(TWO, s, id=f"two-ramps-{s}") for s in range(4))])
def test_the_stress_sites_finish_every_cycle_without_breaking_a_rule(net: Network,
                                                                     seed: int) -> None:
    took = run_shift(net, seed, n_trucks=10, cycles=2)
    # a sanity bound: no truck finishes quicker than its legs driven unhindered
    def unhindered(a: str, b: str, speed: float) -> float:
        return float(np.linalg.norm(np.diff(net.route(a, b), axis=0), axis=1).sum()) / speed

    shortest = min(2 * (unhindered(a, b, 8.0) + unhindered(b, a, 12.0)) + 3 * 30.0
                   for (a, b, _), _ in net.plans)
    assert took >= shortest


@pytest.mark.parametrize("seed", range(5))
def test_the_cycle_search_agrees_with_networkx(seed: int) -> None:
    """The manager's own depth-first search (it runs on every grant) against networkx's:
    a cycle exactly when networkx finds one, and what it returns is a cycle of the graph."""
    from dispatcher.traffic.manager import _find_cycle

    rng = np.random.default_rng(seed)
    for _ in range(200):
        n = int(rng.integers(1, 9))
        nodes = [f"t{i}" for i in range(n)]
        waits = {u: sorted({nodes[int(j)] for j in rng.integers(0, n, int(rng.integers(0, 3)))})
                 for u in nodes}
        g = nx.DiGraph([(u, v) for u, vs in waits.items() for v in vs])
        g.add_nodes_from(nodes)
        cycle = _find_cycle(waits)
        try:
            nx.find_cycle(g)
            has = True
        except nx.NetworkXNoCycle:
            has = False
        assert bool(cycle) == has
        for a, b in zip(cycle, cycle[1:] + cycle[:1], strict=True):
            assert b in waits[a]
