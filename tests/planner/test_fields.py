"""Distance fields against two oracles: networkx Dijkstra over the exported move graph (the
whole field, every cell) and the planner's exact A* (every pair of the demo site's places,
both profiles), plus the read-out route's own legality and cost."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from dispatcher.site import builtin_site
from planner import PlanOptions, Terrain, Unreachable, VehicleProfile, plan
from planner.errors import InvalidOptions, StartBlocked
from planner.export import to_networkx
from planner.fields import build_field, route_from_field
from planner.search import path_metrics

SITE = builtin_site("demo")


def random_terrain(seed: int, shape: tuple[int, int] = (24, 31)) -> Terrain:
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(0.0, 0.35, size=shape), axis=1)  # ridges steeper than the limit
    blocked = rng.random(shape) < 0.12
    return Terrain(z, blocked=blocked, cell_x=3.0, cell_y=4.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("connectivity", [4, 8])
def test_a_field_is_dijkstra_from_its_source_at_every_cell(seed: int, connectivity: int) -> None:
    t = random_terrain(seed)
    profile = VehicleProfile(grade_limit=0.12)
    free = [(int(c), int(r)) for r, c in np.argwhere(~t.blocked)]
    source = free[len(free) // 2]
    f = build_field(t, source, profile, connectivity=connectivity)
    dist = nx.single_source_dijkstra_path_length(to_networkx(t, profile, connectivity),
                                                 source, weight="weight")
    for cell in free:
        want = dist.get(cell, math.inf)
        got = f.cost_from(t, cell)
        if math.isinf(want):
            assert math.isinf(got), cell
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9), cell
    assert f.nbytes == 8 * (t.shape[0] + 2) * (t.shape[1] + 2)


@pytest.mark.parametrize("profile_name", ["loaded", "empty"])
def test_read_out_routes_are_the_exact_optimum_to_and_from_every_place(
        profile_name: str) -> None:
    t, profile = SITE.terrain, SITE.profile(profile_name)
    places = sorted(t.locations)
    for source in places:
        f = build_field(t, source, profile)
        for start in places:
            r = route_from_field(f, t, start)
            exact = plan(t, start, source, profile, PlanOptions(algorithm="exact"))
            assert r.cost == pytest.approx(exact.cost, rel=1e-9, abs=1e-12), (start, source)
            assert r.cells[0] == t.locations[start] and r.cells[-1] == t.locations[source]
            cells = np.asarray(r.cells)
            steps = np.abs(np.diff(cells, axis=0))
            assert steps.max(initial=0) <= 1 and (steps.sum(axis=1) > 0).all()
            assert not t.blocked[cells[:, 1], cells[:, 0]].any()
            _, cost, eta, grade = path_metrics(t, cells, profile)
            assert cost == pytest.approx(r.cost, rel=1e-9, abs=1e-12)
            assert (eta, grade) == (r.eta_s, r.max_grade_pct)
            assert grade <= profile.grade_limit * 100 + 1e-9
            back = plan(t, source, start, profile, PlanOptions(algorithm="exact"))
            assert back.cost == pytest.approx(r.cost, rel=1e-9, abs=1e-12)  # symmetric


def test_a_field_refuses_another_terrain_a_blocked_start_and_an_unreachable_one() -> None:
    z = np.zeros((5, 7))
    blocked = np.zeros((5, 7), bool)
    blocked[:, 3] = True  # a wall: the right side cannot be reached
    t = Terrain(z, blocked=blocked)
    f = build_field(t, (0, 0))
    assert math.isinf(f.cost_from(t, (6, 4))) and f.cost_from(t, (2, 4)) > 0
    with pytest.raises(Unreachable):
        route_from_field(f, t, (6, 4))
    with pytest.raises(StartBlocked):
        route_from_field(f, t, (3, 2))
    with pytest.raises(StartBlocked):
        build_field(t, (3, 0))
    other = Terrain(z + 1.0, blocked=blocked)
    with pytest.raises(InvalidOptions, match="built on terrain"):
        route_from_field(f, other, (1, 1))
    assert route_from_field(f, t, (0, 0)).cells == ((0, 0),)
