"""The synthetic pit's road layer (planner.synthetic.pit_roads): coverage, junctions, grades."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
import shapely

from planner import VehicleProfile
from planner.errors import TerrainError
from planner.graph import move_graph
from planner.roads import RoadLayer, apply_roads, rasterise
from planner.synthetic import (
    OpenPit,
    build_open_pit,
    builtin_pit,
    builtin_roads,
    builtin_terrain,
    pit_roads,
)
from planner.terrain import Terrain

LIMIT = VehicleProfile().grade_limit
NAMES = ("shovel-1", "shovel-2", "shovel-3", "crusher", "dump-1", "park")
PITS = {"demo": None, "300@4 seed 11": (300, 4.0, 11), "200@4 seed 3": (200, 4.0, 3),
        "120@2 seed 4": (120, 2.0, 4), "50@5 seed 0": (50, 5.0, 0)}


@pytest.fixture(scope="module", params=list(PITS))
def pit_and_layer(request: pytest.FixtureRequest) -> tuple[OpenPit, RoadLayer]:
    args = PITS[request.param]
    if args is None:
        return builtin_pit("demo"), builtin_roads("demo")
    size, cell, seed = args
    pit = build_open_pit(size, cell, seed=seed)
    return pit, pit_roads(pit)


def trace(terrain: Terrain, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Cells under a segment: its ends and the midpoints of 2**k pieces (<= 1/8 cell each),
    each to the nearest cell centre; consecutive repeats dropped."""
    step = min(terrain.cell_x, terrain.cell_y) / 8.0
    k = max(0, math.ceil(math.log2(max(float(np.hypot(*(p1 - p0))) / step, 1.0))))
    s = np.concatenate([[0.0], (np.arange(2**k) + 0.5) / 2**k, [1.0]])
    xy = p0 + s[:, None] * (p1 - p0)
    cells = np.floor((xy - np.asarray(terrain.origin)) / [terrain.cell_x, terrain.cell_y]
                     + 0.5).astype(np.int64)
    keep = np.concatenate([[True], np.any(cells[1:] != cells[:-1], axis=1)])
    return cells[keep]


def steepest_step(terrain: Terrain, points: tuple[tuple[float, float], ...]) -> float:
    """The steepest |dz| / run between successive cells under a polyline (z of the terrain)."""
    worst = 0.0
    p = np.asarray(points)
    for a, b in itertools.pairwise(p):
        cells = trace(terrain, a, b)
        assert (cells >= 0).all() and (cells[:, 0] < terrain.cols).all() and (
            cells[:, 1] < terrain.rows).all()
        assert not terrain.blocked[cells[:, 1], cells[:, 0]].any()
        if len(cells) < 2:
            continue
        z = terrain.z[cells[:, 1], cells[:, 0]]
        run = np.hypot(np.diff(cells[:, 0]) * terrain.cell_x, np.diff(cells[:, 1]) * terrain.cell_y)
        worst = max(worst, float(np.max(np.abs(np.diff(z)) / run)))
    return worst


def test_the_layer_has_the_ramp_rim_roads_access_roads_and_zones() -> None:
    layer = builtin_roads("demo")
    pit = builtin_pit("demo")
    names = [r.name for r in layer.roads]
    assert names == ["ramp", "crusher-road", "dump-1-road", "park-road", "shovel-2-access",
                     "shovel-3-access", "shovel-1-access"]
    assert layer.off_road == "forbid"
    ramp = layer.road("ramp")
    assert ramp.width_m == pit.ramp_width_m and ramp.lanes == 2 and ramp.speed_limit_kph == 30.0
    assert 10 <= len(ramp.points) <= 100  # simplified: tens of points, not thousands
    for r in layer.roads[1:4]:
        assert 20.0 <= r.width_m <= 25.0 and r.lanes == 2 and r.speed_limit_kph == 45.0
    for r in layer.roads[4:]:
        assert r.speed_limit_kph == 30.0
    for r in layer.roads:
        assert len(r.points) <= 100 and not r.one_way
    assert {z.name for z in layer.zones} == {"shovel-1-floor", "shovel-2-loading",
                                             "shovel-3-loading", "crusher-pad", "dump-1-tip",
                                             "park-yard"}
    for z in layer.zones:
        assert z.speed_limit_kph == 20.0 and shapely.Polygon(z.polygon).is_valid


def test_builtin_roads_is_cached_and_the_terrain_stays_road_free() -> None:
    assert builtin_roads("demo") is builtin_roads("demo")
    t = builtin_terrain("demo")
    assert t.roads is None and t.speed_cap is None and not t.blocked.all()
    with pytest.raises(TerrainError, match="unknown site"):
        builtin_roads("moon")


def test_the_ramp_road_covers_the_ramp(pit_and_layer: tuple[OpenPit, RoadLayer]) -> None:
    pit, layer = pit_and_layer
    ramp_only = rasterise(pit.terrain, RoadLayer(roads=(layer.road("ramp"),)))
    assert ramp_only.allowed[pit.ramp].mean() >= 0.95


def test_every_location_lies_in_a_free_zone(pit_and_layer: tuple[OpenPit, RoadLayer]) -> None:
    pit, layer = pit_and_layer
    for name in NAMES:
        x, y, _ = pit.terrain.world(*pit.terrain.locations[name])
        spot = shapely.Point(x, y)
        assert any(shapely.Polygon(z.polygon).covers(spot) for z in layer.zones), name


def test_every_road_starts_on_another_and_ends_at_a_location(
        pit_and_layer: tuple[OpenPit, RoadLayer]) -> None:
    pit, layer = pit_and_layer
    t = pit.terrain
    spots = {t.world(c, r)[:2] for c, r in t.locations.values()}
    for road in layer.roads[1:]:
        start = shapely.Point(road.points[0])
        gaps = [shapely.distance(shapely.LineString(o.points), start) - o.width_m / 2
                for o in layer.roads if o is not road]
        assert min(gaps) <= 0.0, (road.name, gaps)
        assert road.points[-1] in spots, road.name


def test_all_locations_connected_for_both_load_states(
        pit_and_layer: tuple[OpenPit, RoadLayer]) -> None:
    pit, layer = pit_and_layer
    t = apply_roads(pit.terrain, layer)
    for profile in (VehicleProfile(), VehicleProfile().empty()):
        graph = move_graph(t, profile.grade_limit)
        labels = {int(graph.component[graph.index(*t.locations[n])]) for n in NAMES}
        assert len(labels) == 1 and min(labels) >= 0


def test_no_road_climbs_steeper_than_the_grade_limit(
        pit_and_layer: tuple[OpenPit, RoadLayer]) -> None:
    pit, layer = pit_and_layer
    for road in layer.roads:
        assert steepest_step(pit.terrain, road.points) <= LIMIT + 0.01, road.name


def test_a_layer_with_a_pair_cut_off_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import planner.synthetic as synthetic

    real = synthetic.apply_roads

    def cut_park(terrain: Terrain, layer: RoadLayer) -> Terrain:
        out = real(terrain, layer)
        c, r = out.locations["park"]
        blocked = out.blocked.copy()
        blocked[r - 1:r + 2, c - 1:c + 2] = True
        blocked[r, c] = False
        return out.replace(blocked=blocked)

    monkeypatch.setattr(synthetic, "apply_roads", cut_park)
    with pytest.raises(TerrainError, match=r"no route from .*'park'"):
        pit_roads(build_open_pit(60, 5.0, seed=1))


def test_the_demo_layer_builds_fast() -> None:
    pit = build_open_pit(200, 4.0, seed=7)  # the demo's arguments, not the cached pit
    start = time.perf_counter()
    pit_roads(pit)
    assert time.perf_counter() - start < 5.0


@pytest.mark.slow
def test_the_2000_cell_bench_pit() -> None:
    pit = build_open_pit(2000, 1.0, seed=0)
    layer = pit_roads(pit)
    ramp_only = rasterise(pit.terrain, RoadLayer(roads=(layer.road("ramp"),)))
    assert ramp_only.allowed[pit.ramp].mean() >= 0.95
    for road in layer.roads:
        assert len(road.points) <= 200
        assert steepest_step(pit.terrain, road.points) <= LIMIT + 0.01, road.name


# -- more shovels and dumps; the built-in 2 km pit ------------------------------------------


def test_the_builtin_pits_layer_has_a_road_per_location_and_connects_them_all() -> None:
    pit, layer = builtin_pit("pit"), builtin_roads("pit")
    t = pit.terrain
    bench = sorted((n for n in t.locations if n.startswith("shovel-") and n != "shovel-1"),
                   key=lambda n: int(n.split("-")[1]))
    assert [r.name for r in layer.roads] == [
        "ramp", "crusher-road", "dump-1-road", "dump-2-road", "park-road",
        *(f"{n}-access" for n in bench), "shovel-1-access"]
    assert len(bench) == 5
    assert {z.name for z in layer.zones} == {
        "shovel-1-floor", *(f"{n}-loading" for n in bench), "crusher-pad", "dump-1-tip",
        "dump-2-tip", "park-yard"}
    for name in t.locations:
        x, y, _ = t.world(*t.locations[name])
        assert any(shapely.Polygon(z.polygon).covers(shapely.Point(x, y))
                   for z in layer.zones), name
    roaded = apply_roads(t, layer)
    for profile in (VehicleProfile(), VehicleProfile().empty()):
        graph = move_graph(roaded, profile.grade_limit)
        labels = {int(graph.component[graph.index(*t.locations[n])]) for n in t.locations}
        assert len(labels) == 1 and min(labels) >= 0, profile.name
    for road in layer.roads:
        assert steepest_step(t, road.points) <= LIMIT + 0.01, road.name


def test_a_junction_is_never_where_a_road_cuts_a_corner_of_the_next_bench() -> None:
    # nine shovels on a 9-bench pit: shovel-7's way (bench 6) runs beside shovel-3's road
    # (bench 5), whose centreline passes the edge of a bench-6 cell; joining it there, a step
    # of a bench, left shovel-7 cut off
    pit = build_open_pit(200, 4.0, seed=0, shovels=9, dumps=3)
    layer = pit_roads(pit)  # TerrainError if any pair is cut off
    assert "shovel-7-access" in layer.names and "dump-3-road" in layer.names
