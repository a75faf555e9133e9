"""The drivable-route contract of issue 14, on routes the dispatcher publishes for the demo.

Checked with this file's own geometry (circumradius of three points, grade of a
step, distance to a road's centreline, point in a polygon), not the planner's:

- every three consecutive waypoints at least 1 m apart, away from the first and
  last 30 m of the leg and from a reported tight turn, lie on a circle of
  radius >= the profile's ``turning_radius_m``;
- every step's grade ``|dz| / horizontal`` is <= the grade limit + 0.5 %;
- every waypoint lies on a road (within half its width of the centreline) or in
  a free zone, within half a cell's diagonal (the raster's rule: a cell is on
  the road when its centre is);
- the ETA is the sum of step / min(slope speed, the step's limit).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence

import pytest

from dispatcher.protocol import Point, Route, RouteRequest, decode, encode
from dispatcher.protocol.keys import Keys
from dispatcher.server import in_process
from dispatcher.site import Site, builtin_site
from dispatcher.transport.bus import Bus

SITE: Site = builtin_site("demo")
KEYS = Keys("mine", SITE.name)
WAIT_S = 120.0  # a cold compile of the planner's kernels on a busy machine
END_ZONE_M = 30.0


@pytest.fixture(scope="module")
def bus() -> Iterator[Bus]:
    with in_process(SITE, prefix=KEYS.prefix) as client:
        yield client


def ask(bus: Bus, start: str, goal: str, profile: str, mode: str | None = None) -> Route:
    req = RouteRequest(request_id=f"c-{start}-{goal}-{profile}-{mode}",
                       start=Point(location=start), goal=Point(location=goal), profile=profile,
                       mode=mode, timeout_s=WAIT_S)  # type: ignore[arg-type]
    replies = bus.get(KEYS.plan(), encode(req), timeout_s=WAIT_S)
    assert len(replies) == 1 and replies[0].ok, replies
    return decode(Route, replies[0].payload)


def circumradius(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> float:
    """Radius of the circle through three points in the horizontal plane (inf: collinear)."""
    ab, bc, ca = math.dist(a[:2], b[:2]), math.dist(b[:2], c[:2]), math.dist(c[:2], a[:2])
    cross = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return math.inf if cross < 1e-12 else ab * bc * ca / (2.0 * cross)


def seg_distance(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    ax, ay, bx, by = a[0], a[1], b[0], b[1]
    dx, dy = bx - ax, by - ay
    t = 0.0 if dx == dy == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy)
                                                / (dx * dx + dy * dy)))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def inside(p: Sequence[float], polygon: Sequence[Sequence[float]]) -> bool:
    """Ray casting (even-odd)."""
    x, y, hit = p[0], p[1], False
    for (x0, y0), (x1, y1) in zip(polygon, (*polygon[1:], polygon[0]), strict=True):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            hit = not hit
    return hit


def on_allowed_ground(p: Sequence[float], slack: float) -> bool:
    roads = SITE.roads
    for r in roads.roads:
        if any(seg_distance(p, a, b) <= r.width_m / 2 + slack
               for a, b in itertools.pairwise(r.points)):
            return True
    for z in roads.zones:
        poly = z.polygon
        if inside(p, poly) or any(seg_distance(p, a, b) <= slack
                                  for a, b in zip(poly, (*poly[1:], poly[0]), strict=True)):
            return True
    return False


def check_contract(route: Route) -> None:
    prof = SITE.profile(route.profile)
    pts = [tuple(w) for w in route.waypoints]
    assert route.drivable is True
    # the distance driven to each point, horizontally
    along = [0.0]
    for a, b in itertools.pairwise(pts):
        along.append(along[-1] + math.dist(a[:2], b[:2]))
    total = along[-1]
    tight = [(t.x, t.y) for t in route.tight_turns or ()]
    radii = []
    for i in range(1, len(pts) - 1):
        a, b, c = pts[i - 1], pts[i], pts[i + 1]
        if math.dist(a[:2], b[:2]) < 1.0 or math.dist(b[:2], c[:2]) < 1.0:
            continue
        if along[i - 1] < END_ZONE_M or along[i + 1] > total - END_ZONE_M:
            continue
        r = circumradius(a, b, c)
        radii.append(r)
        if any(math.dist(b[:2], t) <= 2 * prof.turning_radius_m for t in tight):
            continue
        assert r >= prof.turning_radius_m - 1e-6, (route.route_id, i, b, r)
    finite = [r for r in radii if r < math.inf]
    if finite:
        assert route.min_turn_radius_m == pytest.approx(min(finite), rel=1e-6)
    for a, b in itertools.pairwise(pts):
        h = math.dist(a[:2], b[:2])
        if h > 1e-9:
            assert abs(b[2] - a[2]) / h <= prof.grade_limit + 0.005, (route.route_id, a, b)
    slack = math.hypot(SITE.terrain.cell_x, SITE.terrain.cell_y) / 2
    off = [p for p in pts if not on_allowed_ground(p, slack)]
    assert not off, f"{route.route_id}: {len(off)} points off the roads and zones, e.g. {off[0]}"
    # the ETA: each step at min(slope speed, its limit)
    limits = route.speed_limits_mps
    assert limits is not None and len(limits) == len(pts) - 1
    eta = 0.0
    for (a, b), cap in zip(itertools.pairwise(pts), limits, strict=True):
        h = math.dist(a[:2], b[:2])
        grade = 0.0 if h < 1e-9 else (b[2] - a[2]) / h
        v = prof.v0_mps / (1 + abs(grade) / prof.rolling_resistance)
        eta += math.dist(a, b) / (v if cap is None else min(v, cap))
    assert route.cruise_eta_s == pytest.approx(eta, rel=1e-9)
    # the published ETA adds acceleration and braking (planner.motion, tested on its own)
    assert route.eta_s > route.cruise_eta_s


PAIRS = [(a, b) for a in sorted(SITE.terrain.locations) for b in sorted(SITE.terrain.locations)
         if a != b]


@pytest.mark.parametrize("profile", ["loaded", "empty"])
def test_every_route_between_the_demos_places_is_drivable(bus: Bus, profile: str) -> None:
    tight_routes = 0
    for start, goal in PAIRS:
        route = ask(bus, start, goal, profile)
        check_contract(route)
        first, last = SITE.terrain.world(*SITE.terrain.locations[start]), \
            SITE.terrain.world(*SITE.terrain.locations[goal])
        assert route.waypoints[0][:2] == pytest.approx(first[:2])
        assert route.waypoints[-1][:2] == pytest.approx(last[:2])
        tight_routes += bool(route.tight_turns)
    # the demo's junctions have hairpins no 15 m curve fits: they are said, not hidden
    assert 0 < tight_routes < len(PAIRS)


def test_routes_over_the_road_graph_keep_the_contract(bus: Bus) -> None:
    for start, goal in PAIRS[::3]:
        route = ask(bus, start, goal, "loaded", mode="roads")
        check_contract(route)
