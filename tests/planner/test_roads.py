"""Road layers on the grid (planner.roads): rasterise and apply_roads.

Which cells a road covers is checked against a distance-to-polyline written
here from the geometry (clamped projection onto each segment), not against
shapely: a cell is on the road when its centre lies within half the width of
the centreline.
"""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest

from planner import InvalidOptions, Terrain, TerrainError
from planner.roads import FreeZone, Road, RoadLayer, apply_roads, kph, rasterise

CELL = 4.0
ROWS, COLS = 60, 80


def terrain(**kw: object) -> Terrain:
    return Terrain(np.zeros((ROWS, COLS)), cell_x=CELL, cell_y=CELL, origin=(10.0, -20.0),
                   **kw)  # type: ignore[arg-type]


def centres(t: Terrain) -> tuple[np.ndarray, np.ndarray]:
    xs = t.origin[0] + np.arange(t.cols) * t.cell_x
    ys = t.origin[1] + np.arange(t.rows) * t.cell_y
    return np.meshgrid(xs, ys)


def distance_to_polyline(px: np.ndarray, py: np.ndarray,
                         points: tuple[tuple[float, float], ...]) -> np.ndarray:
    best = np.full(px.shape, np.inf)
    for (x0, y0), (x1, y1) in pairwise(points):
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((px - x0) * dx + (py - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        best = np.minimum(best, np.hypot(px - (x0 + t * dx), py - (y0 + t * dy)))
    return best


BENT = Road("bent", ((30.0, 10.0), (150.0, 90.0), (290.0, 70.0)), width_m=18.0,
            speed_limit_kph=40.0)
STRAIGHT = Road("straight", ((100.0, -15.0), (100.0, 200.0)), width_m=12.0,
                speed_limit_kph=25.0)
ZONE = FreeZone("crusher", ((200.0, 120.0), (300.0, 120.0), (300.0, 200.0), (200.0, 200.0)),
                speed_limit_kph=15.0)


def test_cells_on_a_road_are_those_within_half_its_width() -> None:
    t = terrain()
    raster = rasterise(t, RoadLayer(roads=(BENT,)))
    px, py = centres(t)
    d = distance_to_polyline(px, py, BENT.points)
    clear = np.abs(d - BENT.width_m / 2) > 0.1  # round ends are polygons: not at the outline
    on = d <= BENT.width_m / 2
    assert clear.mean() > 0.95 and on.sum() > 100
    assert np.array_equal((raster.road >= 0)[clear], on[clear])
    assert np.array_equal(raster.allowed[clear], on[clear])
    assert (raster.zone == -1).all()
    assert np.allclose(raster.speed_cap[raster.road == 0], kph(40.0))
    assert np.isinf(raster.speed_cap[raster.road < 0]).all()
    for a in (raster.allowed, raster.road, raster.zone, raster.speed_cap):
        assert not a.flags.writeable


def test_overlaps_take_the_lower_cap_and_zones_cap_too() -> None:
    t = terrain()
    layer = RoadLayer(roads=(BENT, STRAIGHT), zones=(ZONE,))
    raster = rasterise(t, layer)
    px, py = centres(t)
    on_bent = distance_to_polyline(px, py, BENT.points) < BENT.width_m / 2 - 0.1
    d_straight = distance_to_polyline(px, py, STRAIGHT.points)
    on_straight = d_straight < STRAIGHT.width_m / 2 - 0.1
    off_straight = d_straight > STRAIGHT.width_m / 2 + 0.1
    both = on_bent & on_straight
    assert both.any()
    assert (raster.road[both] == 1).all()  # the 25 km/h road wins where they overlap
    assert np.allclose(raster.speed_cap[both], kph(25.0))
    assert np.allclose(raster.speed_cap[on_bent & off_straight], kph(40.0))
    in_zone = (px > 200.5) & (px < 299.5) & (py > 120.5) & (py < 199.5)
    assert (raster.zone[in_zone] == 0).all() and raster.allowed[in_zone].all()
    assert np.allclose(raster.speed_cap[in_zone], kph(15.0))  # below both roads' limits
    outside = (px < 199.5) | (px > 300.5) | (py < 119.5) | (py > 200.5)
    assert (raster.zone[outside] == -1).all()


def test_forbid_blocks_off_road_and_slow_caps_it() -> None:
    rock = np.zeros((ROWS, COLS), dtype=bool)
    rock[5, 5] = True  # off road, and a rock on the road
    c, r = 22, 11  # (98, 24) m: on the straight road
    rock[r, c] = True
    t = terrain(blocked=rock)
    forbid = RoadLayer(roads=(BENT, STRAIGHT), zones=(ZONE,), off_road="forbid")
    raster = rasterise(t, forbid)
    assert raster.allowed[r, c]
    tf = apply_roads(t, forbid)
    assert np.array_equal(tf.blocked, rock | ~raster.allowed)
    assert tf.speed_cap is not None
    assert np.array_equal(tf.speed_cap, raster.speed_cap)
    assert tf.version != t.version
    slow = RoadLayer(roads=(BENT, STRAIGHT), zones=(ZONE,), off_road="slow",
                     off_road_speed_kph=12.0)
    ts = apply_roads(t, slow)
    assert np.array_equal(ts.blocked, rock)
    assert ts.speed_cap is not None
    off = ~rasterise(t, slow).allowed
    assert np.allclose(ts.speed_cap[off], kph(12.0))
    assert np.allclose(ts.speed_cap[~off], raster.speed_cap[~off])


def test_an_empty_layer_returns_the_same_terrain() -> None:
    t = terrain()
    assert RoadLayer().empty
    assert apply_roads(t, RoadLayer()) is t
    assert apply_roads(t, RoadLayer(off_road="slow")) is t


def test_a_layer_of_zones_without_caps_sets_no_caps() -> None:
    t = terrain()
    layer = RoadLayer(zones=(FreeZone("park", ((10, -20), (60, -20), (60, 30))),))
    out = apply_roads(t, layer)
    assert out.speed_cap is None and out.blocked.sum() > 0.9 * t.blocked.size


def test_a_location_off_road_is_refused_where_off_road_is_forbidden() -> None:
    t = terrain(locations={"shovel": (2, 50), "on_road": (23, 30)})
    layer = RoadLayer(roads=(STRAIGHT,))
    assert rasterise(t, layer).allowed[30, 23]
    with pytest.raises(TerrainError, match="shovel"):
        apply_roads(t, layer)
    assert apply_roads(t, RoadLayer(roads=(STRAIGHT,), off_road="slow")).locations == {
        "shovel": (2, 50), "on_road": (23, 30)}


def test_bad_layers_are_refused() -> None:
    with pytest.raises(InvalidOptions, match="at least 2 points"):
        Road("stub", ((0.0, 0.0),))
    with pytest.raises(InvalidOptions, match="lanes"):
        Road("wide", ((0, 0), (1, 1)), lanes=3)  # type: ignore[arg-type]
    with pytest.raises(InvalidOptions, match="width_m"):
        Road("thin", ((0, 0), (1, 1)), width_m=0.0)
    with pytest.raises(InvalidOptions, match="not finite"):
        Road("nan", ((0, 0), (math.nan, 1)))
    with pytest.raises(InvalidOptions, match="used twice"):
        RoadLayer(roads=(BENT,), zones=(FreeZone("bent", ((0, 0), (1, 0), (0, 1))),))
    with pytest.raises(InvalidOptions, match="off_road"):
        RoadLayer(off_road="maybe")  # type: ignore[arg-type]
    bow_tie = FreeZone("tie", ((0, 0), (100, 100), (100, 0), (0, 100)))
    with pytest.raises(InvalidOptions, match="crosses itself"):
        rasterise(terrain(), RoadLayer(zones=(bow_tie,)))
    assert kph(36.0) == pytest.approx(10.0)
    assert BENT.speed_limit_mps == pytest.approx(40 / 3.6)
