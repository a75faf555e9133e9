"""The road graph (planner.road_graph): geometry, travel times and routes on the roads.

Every terrain is hand-built: a 100 x 100 grid of 4 m cells (x = 4 col, y = 4 row),
flat or on a constant grade along x, with roads whose junctions, lengths and
times are written out below from the geometry and the speed rule
v = min(limit, v0 / (1 + |i| / f)).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from itertools import pairwise
from typing import Any

import networkx as nx
import numpy as np
import pytest

from planner import InvalidOptions, PlanOptions, Terrain, Unreachable, VehicleProfile
from planner.graph import DIRECTIONS, move_graph
from planner.road_graph import plan_on_roads, road_graph, travel_time_matrix
from planner.roads import FreeZone, Road, RoadLayer, apply_roads, kph, rasterise
from planner.search import path_metrics, plan

CELL = 4.0
N = 100
LOADED = VehicleProfile()
EMPTY = LOADED.empty()
PROFILES = (LOADED, EMPTY)
V0_LOADED = 1_530_000 / 111_834  # eta P / (m g f), below the 60 km/h cap
V0_EMPTY = 60 / 3.6  # capped
F = 0.03


def terrain(slope: float = 0.0, **kw: Any) -> Terrain:
    """N x N cells of 4 m, z = slope * x."""
    x = np.arange(N) * CELL
    return Terrain(np.tile(slope * x, (N, 1)), cell_x=CELL, cell_y=CELL, **kw)


def nodes_by_xy(g: nx.DiGraph) -> dict[tuple[float, float], Any]:
    return {tuple(round(v, 6) for v in d["xy"]): n for n, d in g.nodes(data=True)}


def weight(name: str) -> Callable[[Any, Any, dict[str, Any]], float]:
    return lambda u, v, d: d["travel_s"][name]


# -- geometry -----------------------------------------------------------------------


def test_cross_of_two_roads() -> None:
    layer = RoadLayer(roads=(Road("ew", ((20, 200), (380, 200))),
                             Road("ns", ((200, 20), (200, 380)))))
    t = apply_roads(terrain(), layer)
    g = road_graph(t, layer, PROFILES)
    assert g.number_of_nodes() == 5 and g.number_of_edges() == 8
    at = nodes_by_xy(g)
    assert set(at) == {(20, 200), (380, 200), (200, 20), (200, 380), (200, 200)}
    assert g.nodes[at[200, 200]]["kind"] == "junction"
    assert g.nodes[at[200, 200]]["roads"] == ("ew", "ns")
    assert {g.nodes[at[p]]["kind"] for p in at if p != (200, 200)} == {"end"}
    assert g.graph["terrain_version"] == t.version
    assert {d["segment_id"] for *_, d in g.edges(data=True)} == {"ew:0", "ew:1", "ns:0", "ns:1"}
    for u, v, d in g.edges(data=True):
        assert d["length_m"] == pytest.approx(180.0, abs=1e-9)
        assert g.has_edge(v, u) and g.edges[v, u]["segment_id"] == d["segment_id"]
        # the piece runs from u to v, samples at most a cell apart, z from the (flat) terrain
        assert tuple(d["points"][0, :2]) == g.nodes[u]["xy"]
        assert tuple(d["points"][-1, :2]) == g.nodes[v]["xy"]
        steps = np.hypot(*np.diff(d["points"][:, :2], axis=0).T)
        assert steps.max() <= CELL + 1e-9 and (d["points"][:, 2] == 0).all()
        # both roads 45 km/h = 12.5 m/s, below either truck's level speed, crossing included
        assert d["travel_s"]["loaded"] == pytest.approx(180 / 12.5, rel=1e-12)
        assert d["travel_s"]["empty"] == pytest.approx(180 / 12.5, rel=1e-12)
        assert (d["grade_pct"], d["mean_grade_pct"], d["lanes"], d["one_way"]) == (
            0.0, 0.0, 2, False)


@pytest.mark.parametrize("end_y", [106.0, 95.0, 100.0])  # 6 m short, 5 m past, exactly on
def test_t_junction_end_snaps_onto_the_road(end_y: float) -> None:
    layer = RoadLayer(roads=(Road("main", ((20, 100), (380, 100)), width_m=20.0),
                             Road("spur", ((200, 300), (200, end_y)))))
    g = road_graph(terrain(), layer, PROFILES)
    at = nodes_by_xy(g)
    assert set(at) == {(20, 100), (380, 100), (200, 300), (200, 100)}
    assert g.nodes[at[200, 100]]["kind"] == "junction"
    assert g.number_of_edges() == 6
    assert g.edges[at[200, 300], at[200, 100]]["length_m"] == pytest.approx(200.0, abs=1e-9)
    assert g.edges[at[20, 100], at[200, 100]]["length_m"] == pytest.approx(180.0, abs=1e-9)
    assert g.edges[at[200, 100], at[380, 100]]["segment_id"] == "main:1"


def test_end_beyond_half_width_does_not_snap() -> None:
    layer = RoadLayer(roads=(Road("main", ((20, 100), (380, 100)), width_m=20.0),
                             Road("spur", ((200, 300), (200, 112)))))  # 12 m > 10 m
    g = road_graph(terrain(), layer, PROFILES)
    assert g.number_of_nodes() == 4 and g.number_of_edges() == 4
    assert {d["kind"] for _, d in g.nodes(data=True)} == {"end"}


def test_one_way_road_has_one_direction_only() -> None:
    layer = RoadLayer(roads=(Road("up", ((200, 380), (200, 20)), one_way=True),
                             Road("across", ((20, 200), (380, 200)))))
    g = road_graph(terrain(), layer, PROFILES)
    at = nodes_by_xy(g)
    assert g.number_of_edges() == 2 + 4
    a, j, b = at[200, 380], at[200, 200], at[200, 20]
    assert g.has_edge(a, j) and g.has_edge(j, b)
    assert not g.has_edge(j, a) and not g.has_edge(b, j)
    assert g.edges[a, j]["one_way"] and g.edges[a, j]["segment_id"] == "up:0"
    assert tuple(g.edges[a, j]["points"][0, :2]) == (200.0, 380.0)
    assert g.has_edge(at[20, 200], j) and g.has_edge(j, at[20, 200])


def test_parallel_roads_between_two_nodes_get_a_via_node() -> None:
    layer = RoadLayer(roads=(Road("a", ((40, 40), (40, 360), (360, 360))),
                             Road("b", ((40, 40), (360, 360)))))
    g = road_graph(terrain(), layer, PROFILES)
    kinds = sorted(d["kind"] for _, d in g.nodes(data=True))
    assert kinds == ["junction", "junction", "via"]
    at = nodes_by_xy(g)
    assert g.nodes[at[200, 200]]["kind"] == "via"
    assert g.edges[at[40, 40], at[360, 360]]["road"] == "a"
    assert g.edges[at[40, 40], at[200, 200]]["segment_id"] == "b:0"
    assert g.edges[at[200, 200], at[360, 360]]["segment_id"] == "b:1"


def test_overlapping_roads_and_a_loop() -> None:
    # b runs on a from x = 200 to 300: the overlap's ends are junctions, each road keeps
    # its own pieces (b's 200..300 piece gets a via node: a's joins the same two nodes)
    layer = RoadLayer(roads=(Road("a", ((20, 100), (300, 100))),
                             Road("b", ((200, 100), (380, 100)))))
    g = road_graph(terrain(), layer, PROFILES)
    at = nodes_by_xy(g)
    assert {p: g.nodes[n]["kind"] for p, n in at.items()} == {
        (20, 100): "end", (200, 100): "junction", (250, 100): "via", (300, 100): "junction",
        (380, 100): "end"}
    assert sorted(d["length_m"] for *_, d in g.edges(data=True) if d["road"] == "b") == [
        50, 50, 50, 50, 80, 80]
    # a closed loop alone: its end node and two via nodes at its thirds, 800 m in all
    loop = RoadLayer(roads=(Road("loop", ((100, 100), (300, 100), (300, 300), (100, 300),
                                          (100, 100))),))
    g = road_graph(terrain(), loop, PROFILES)
    assert sorted(d["kind"] for _, d in g.nodes(data=True)) == ["end", "via", "via"]
    assert g.number_of_edges() == 6
    assert sum(d["length_m"] for *_, d in g.edges(data=True)) == pytest.approx(1600.0)


def test_free_zones_at_the_ends() -> None:
    zones = (FreeZone("pit", ((0, 0), (60, 0), (60, 60), (0, 60))),
             FreeZone("dump", ((340, 340), (396, 340), (396, 396), (340, 396))))
    layer = RoadLayer(roads=(Road("haul", ((40, 40), (360, 360))),), zones=zones)
    g = road_graph(apply_roads(terrain(), layer), layer, PROFILES)
    at = nodes_by_xy(g)
    assert g.nodes[at[40, 40]]["zones"] == ("pit",)
    assert g.nodes[at[360, 360]]["zones"] == ("dump",)


def test_road_leaving_the_grid_is_refused() -> None:
    layer = RoadLayer(roads=(Road("ok", ((20, 20), (100, 20))),
                             Road("runaway", ((20, 40), (500, 40)))))
    with pytest.raises(InvalidOptions, match="runaway"):
        road_graph(terrain(), layer, PROFILES)


# -- physics ------------------------------------------------------------------------


def test_travel_time_on_a_ramp_is_length_over_the_lower_speed() -> None:
    # 5 % along x; a 20 km/h road from x = 20 to x = 380: 360 m across, 18 m up
    layer = RoadLayer(roads=(Road("ramp", ((20, 200), (380, 200)), speed_limit_kph=20.0),))
    t = apply_roads(terrain(slope=0.05), layer)
    g = road_graph(t, layer, PROFILES)
    at = nodes_by_xy(g)
    up = g.edges[at[20, 200], at[380, 200]]
    down = g.edges[at[380, 200], at[20, 200]]
    length = 360 * math.sqrt(1 + 0.05 ** 2)
    limit = 20 / 3.6
    slope_loaded = V0_LOADED / (1 + 0.05 / F)  # 5.13 m/s: the slope binds
    slope_empty = V0_EMPTY / (1 + 0.05 / F)  # 6.25 m/s: the limit binds
    assert slope_loaded < limit < slope_empty
    for e in (up, down):
        assert e["length_m"] == pytest.approx(length, rel=1e-12)
        assert e["grade_pct"] == pytest.approx(5.0, rel=1e-9)
        assert e["mean_grade_pct"] == pytest.approx(5.0, rel=1e-9)
        assert e["speed_limit_mps"] == pytest.approx(limit)
        assert e["travel_s"]["loaded"] == pytest.approx(length / slope_loaded, rel=1e-9)
        assert e["travel_s"]["empty"] == pytest.approx(length / limit, rel=1e-6)  # float32 cap
    assert up["rise_m"] == pytest.approx(18.0) and down["rise_m"] == pytest.approx(-18.0)
    assert g.nodes[at[380, 200]]["z"] == pytest.approx(19.0)
    assert (np.diff(up["points"][:, 2]) > 0).all() and (np.diff(down["points"][:, 2]) < 0).all()


def test_a_road_steeper_than_the_grade_limit_is_impassable() -> None:
    layer = RoadLayer(roads=(Road("wall", ((20, 200), (380, 200))),))
    g = road_graph(terrain(slope=0.2), layer, PROFILES)
    for *_, d in g.edges(data=True):
        assert d["grade_pct"] == pytest.approx(20.0)
        assert d["travel_s"] == {"loaded": math.inf, "empty": math.inf}


def test_speed_limits_differ_per_road_and_caps_meet_at_crossings() -> None:
    roads = (Road("slow", ((20, 100), (380, 100)), speed_limit_kph=30.0),
             Road("fast", ((20, 300), (380, 300)), speed_limit_kph=50.0))
    g = road_graph(terrain(), RoadLayer(roads=roads), PROFILES)
    by_road = {d["road"]: d for *_, d in g.edges(data=True)}
    assert by_road["slow"]["travel_s"]["loaded"] == pytest.approx(360 / kph(30), rel=1e-12)
    assert by_road["fast"]["travel_s"]["loaded"] == pytest.approx(360 / V0_LOADED, rel=1e-12)
    assert by_road["fast"]["travel_s"]["empty"] == pytest.approx(360 / kph(50), rel=1e-12)
    # crossing a 20 km/h road: the terrain caps the shared cells at 20 km/h
    cross = RoadLayer(roads=(Road("fast", ((20, 200), (380, 200)), speed_limit_kph=60.0),
                             Road("lane", ((200, 20), (200, 380)), speed_limit_kph=20.0)))
    g_raw = road_graph(terrain(), cross, PROFILES)
    g_cap = road_graph(apply_roads(terrain(), cross), cross, PROFILES)
    for gg in (g_raw, g_cap):
        assert gg.number_of_edges() == 8
    t_raw = [d["travel_s"]["empty"] for *_, d in g_raw.edges(data=True) if d["road"] == "fast"]
    t_cap = [d["travel_s"]["empty"] for *_, d in g_cap.edges(data=True) if d["road"] == "fast"]
    assert t_raw == pytest.approx([180 / V0_EMPTY] * 4, rel=1e-12)
    # 10 m of the 180 lie in the 20 km/h road: at least 10 m / 5.56 m/s instead of 10 / 16.7
    assert all(c > r + 10 / kph(20) - 10 / V0_EMPTY - 1e-6 for c, r in zip(t_cap, t_raw,
                                                                          strict=True))


def test_networkx_shortest_paths_agree_with_an_independent_dijkstra() -> None:
    # a 3 x 3 lattice of roads, limits 20..60 km/h, one road one-way
    rows = [Road(f"h{k}", ((20, y), (380, y)), speed_limit_kph=20.0 + 15 * k,
                 one_way=(k == 1)) for k, y in enumerate((100, 200, 300))]
    cols = [Road(f"v{k}", ((x, 20), (x, 380)), speed_limit_kph=60.0 - 15 * k)
            for k, x in enumerate((100, 200, 300))]
    layer = RoadLayer(roads=(*rows, *cols))
    g = road_graph(apply_roads(terrain(), layer), layer, PROFILES)
    assert g.number_of_nodes() == 9 + 12
    assert sum(d["kind"] == "junction" for _, d in g.nodes(data=True)) == 9

    def dijkstra(source: Any) -> dict[Any, float]:
        dist = {source: 0.0}
        heap = [(0.0, source)]
        done: set[Any] = set()
        while heap:
            d, u = heapq.heappop(heap)
            if u in done:
                continue
            done.add(u)
            for v in g.successors(u):
                nd = d + g.edges[u, v]["travel_s"]["loaded"]
                if nd < dist.get(v, math.inf):
                    dist[v] = nd
                    heapq.heappush(heap, (nd, v))
        return dist

    w = weight("loaded")
    for s in g.nodes:
        mine = dijkstra(s)
        theirs = nx.single_source_dijkstra_path_length(g, s, weight=w)
        assert mine.keys() == theirs.keys()
        for t, d in mine.items():
            assert theirs[t] == pytest.approx(d, rel=1e-12)
            path = nx.shortest_path(g, s, t, weight=w)
            assert sum(g.edges[a, b]["travel_s"]["loaded"] for a, b in
                       pairwise(path)) == pytest.approx(d, rel=1e-12)


# -- routes on the roads ------------------------------------------------------------

PIT = FreeZone("pit", ((0, 0), (64, 0), (64, 64), (0, 64)))
DUMP = FreeZone("dump", ((332, 332), (396, 332), (396, 396), (332, 396)))
PLACES = {"pit": (8, 8), "dump": (92, 92)}  # (32, 32) m and (368, 368) m


def haul_site(long_kph: float, short_kph: float, *, one_way: bool = False
              ) -> tuple[Terrain, RoadLayer]:
    """A long road round the edge (640 m) and a short diagonal (453 m), pit to dump."""
    layer = RoadLayer(roads=(Road("long", ((40, 40), (40, 360), (360, 360)),
                                  speed_limit_kph=long_kph, one_way=one_way),
                             Road("short", ((40, 40), (360, 360)),
                                  speed_limit_kph=short_kph, one_way=one_way)),
                      zones=(PIT, DUMP))
    return apply_roads(terrain(locations=PLACES), layer), layer


def check_route(t: Terrain, layer: RoadLayer, r: Any, start: tuple[int, int],
                goal: tuple[int, int], profile: VehicleProfile = LOADED,
                connectivity: int = 8) -> None:
    cells = np.asarray(r.path)
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    allowed = rasterise(t, layer).allowed
    assert all(allowed[row, col] and not t.blocked[row, col] for col, row in cells)
    mg = move_graph(t, profile.grade_limit, connectivity)
    for (c0, r0), (c1, r1) in pairwise(cells.tolist()):
        k = DIRECTIONS.index((int(r1 - r0), int(c1 - c0)))  # raises if not 8-neighbours
        assert (int(mg.moves[mg.index(int(c0), int(r0))]) >> k) & 1
    length, cost, eta, grade = path_metrics(t, cells, profile)
    assert (r.length_m, r.cost, r.eta_s, r.max_grade_pct) == (length, cost, eta, grade)
    assert np.allclose(r.points[:, 0], cells[:, 0] * CELL)
    assert np.allclose(r.points[:, 1], cells[:, 1] * CELL)


def on_diagonal(r: Any) -> bool:
    return any(c == row and 25 <= c <= 75 for c, row in r.cells)


def on_long_road(r: Any) -> bool:
    return any(c == 10 and 25 <= row <= 75 for c, row in r.cells)


def test_route_takes_the_fast_long_road_when_it_is_quicker() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0)  # 640 m at 13.7 m/s vs 453 at 4.2
    g = road_graph(t, layer, PROFILES)
    r = plan_on_roads(t, g, "pit", "dump", LOADED)
    assert (r.method, r.algorithm, r.optimal, r.profile) == ("roads", "roads", False, "loaded")
    assert r.terrain_version == t.version
    check_route(t, layer, r, PLACES["pit"], PLACES["dump"])
    assert on_long_road(r) and not on_diagonal(r)
    # the slow diagonal, driven alone, is slower than the route taken
    diagonal = 320 * math.sqrt(2) / kph(15)
    assert r.eta_s < diagonal


def test_route_takes_the_short_road_when_it_is_quicker() -> None:
    t, layer = haul_site(long_kph=20.0, short_kph=45.0)
    g = road_graph(t, layer, PROFILES)
    r = plan_on_roads(t, g, "pit", "dump", EMPTY)
    check_route(t, layer, r, PLACES["pit"], PLACES["dump"], EMPTY)
    assert on_diagonal(r) and not on_long_road(r)


def test_route_with_four_moves_and_the_matrix() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0)
    g = road_graph(t, layer, PROFILES)
    r4 = plan_on_roads(t, g, "pit", "dump", LOADED, options=PlanOptions(connectivity=4))
    check_route(t, layer, r4, PLACES["pit"], PLACES["dump"], connectivity=4)
    assert all(abs(a - c) + abs(b - d) == 1 for (a, b), (c, d) in pairwise(r4.cells))
    m = travel_time_matrix(g, t, PLACES, LOADED)
    assert m["pit", "pit"] == 0.0 and m["dump", "dump"] == 0.0
    r = plan_on_roads(t, g, "pit", "dump", LOADED)
    # the table times the road part along the centrelines, the route along its cells
    assert m["pit", "dump"] == pytest.approx(r.eta_s, rel=0.05)
    assert m["dump", "pit"] == pytest.approx(m["pit", "dump"], rel=1e-9)
    # by hand: the grid legs to and from the end nodes plus the long road's travel_s
    at = nodes_by_xy(g)
    a, b = at[40, 40], at[360, 360]
    legs = (plan(t, PLACES["pit"], (10, 10), LOADED, PlanOptions(algorithm="exact")).eta_s
            + plan(t, (90, 90), PLACES["dump"], LOADED, PlanOptions(algorithm="exact")).eta_s)
    assert m["pit", "dump"] == pytest.approx(
        legs + nx.shortest_path_length(g, a, b, weight=weight("loaded")), rel=1e-12)


def test_a_blocked_cell_on_the_centreline_closes_the_segment() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0)
    rock = t.blocked.copy()
    rock[50, 10] = True  # (40, 200) m: on the long road's centreline
    closed = t.replace(blocked=rock)
    g = road_graph(closed, layer, PROFILES)
    long_edges = [d for *_, d in g.edges(data=True) if d["road"] == "long"]
    assert long_edges and all(d["blocked"] and d["travel_s"]["loaded"] == math.inf
                              for d in long_edges)
    r = plan_on_roads(closed, g, "pit", "dump", LOADED)
    check_route(closed, layer, r, PLACES["pit"], PLACES["dump"])
    assert on_diagonal(r) and not on_long_road(r)


def test_one_way_roads_make_the_way_back_unreachable() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0, one_way=True)
    g = road_graph(t, layer, PROFILES)
    check_route(t, layer, plan_on_roads(t, g, "pit", "dump", LOADED), PLACES["pit"],
                PLACES["dump"])
    with pytest.raises(Unreachable, match="roads connect none"):
        plan_on_roads(t, g, "dump", "pit", LOADED)
    m = travel_time_matrix(g, t, PLACES, LOADED)
    assert math.isfinite(m["pit", "dump"]) and m["dump", "pit"] == math.inf


def test_same_cell_near_cells_and_no_nodes() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0)
    g = road_graph(t, layer, PROFILES)
    one = plan_on_roads(t, g, "pit", "pit", LOADED)
    assert one.cells == (PLACES["pit"],) and one.eta_s == 0.0 and one.method == "roads"
    # two cells in the pit, nearer each other than to the road's end: the grid route
    near = plan_on_roads(t, g, (2, 2), (4, 1), LOADED)
    assert near.method == "search" and near.cells[0] == (2, 2) and near.cells[-1] == (4, 1)
    empty = nx.DiGraph(terrain_version=t.version, profiles=("loaded",))
    assert plan_on_roads(t, empty, "pit", "dump", LOADED).method == "search"


def test_a_graph_of_another_terrain_or_profile_is_refused() -> None:
    t, layer = haul_site(long_kph=60.0, short_kph=15.0)
    g = road_graph(t, layer, [LOADED])
    with pytest.raises(InvalidOptions, match="rebuild"):
        plan_on_roads(terrain(locations=PLACES), g, "pit", "dump", LOADED)
    with pytest.raises(InvalidOptions, match="empty"):
        plan_on_roads(t, g, "pit", "dump", EMPTY)
