"""A site's haul roads and free zones, and what they make of a terrain.

A :class:`RoadLayer` holds the surveyed haul roads (centre polylines in world
metres, with width, lanes, speed limit and one-way flag) and the free zones
(polygons: loading areas, dumps, the crusher pad, the park) where a truck may
manoeuvre off the road. Off-road travel outside the free zones is either
forbidden (``off_road = "forbid"``: those cells are blocked) or slowed to
``off_road_speed_kph`` (``"slow"``: allowed, so a search takes it only where
it pays).

Units: coordinates and widths in metres, speed limits in km/h as a site file
gives them; :attr:`Road.speed_limit_mps` converts.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import shapely
from numpy.typing import NDArray

from planner.errors import InvalidOptions, TerrainError
from planner.terrain import Terrain

__all__ = [
    "OFF_ROAD_RULES",
    "FreeZone",
    "Road",
    "RoadLayer",
    "RoadRaster",
    "apply_roads",
    "cells_under",
    "kph",
    "rasterise",
    "road_polygon",
]

OFF_ROAD_RULES: tuple[str, ...] = ("forbid", "slow")
"""What a site does with off-road ground outside its free zones."""

XY = tuple[float, float]


def kph(speed_kph: float) -> float:
    """km/h to m/s.

    >>> kph(36.0)
    10.0
    """
    return float(speed_kph) / 3.6


def _finite_points(points: Sequence[Sequence[float]], what: str, least: int) -> tuple[XY, ...]:
    out: list[XY] = []
    for p in points:
        try:
            x, y = (float(v) for v in p)
        except (TypeError, ValueError):
            raise InvalidOptions(f"{what}: a point is two numbers [x, y], got {p!r}",
                                 field=what) from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InvalidOptions(f"{what}: point ({x}, {y}) is not finite", field=what)
        out.append((x, y))
    if len(out) < least:
        raise InvalidOptions(f"{what} needs at least {least} points, got {len(out)}", field=what)
    return tuple(out)


def _positive(value: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and value > 0):
        raise InvalidOptions(f"{what} must be a positive number, got {value!r}", field=what)
    return float(value)


@dataclass(frozen=True)
class Road:
    """One haul road: a centre polyline (world metres, at least two points).

    ``width_m`` is the drivable width across the centreline, ``lanes`` 1 or 2
    (a single lane is driven one way at a time: the traffic issue's rule),
    ``speed_limit_kph`` the posted limit, ``one_way`` that it is driven only
    from its first point towards its last.
    """

    name: str
    points: tuple[XY, ...]
    width_m: float = 20.0
    lanes: Literal[1, 2] = 2
    speed_limit_kph: float = 45.0
    one_way: bool = False

    def __post_init__(self) -> None:
        if not self.name:
            raise InvalidOptions("a road needs a name", field="roads")
        what = f"road {self.name!r}"
        object.__setattr__(self, "points", _finite_points(self.points, f"{what} points", 2))
        object.__setattr__(self, "width_m", _positive(self.width_m, f"{what} width_m"))
        object.__setattr__(self, "speed_limit_kph",
                           _positive(self.speed_limit_kph, f"{what} speed_limit_kph"))
        if self.lanes not in (1, 2):
            raise InvalidOptions(f"{what} lanes must be 1 or 2, got {self.lanes!r}",
                                 field=f"{what} lanes")

    @property
    def speed_limit_mps(self) -> float:
        return kph(self.speed_limit_kph)


@dataclass(frozen=True)
class FreeZone:
    """An area where trucks manoeuvre off the road: a simple polygon, at least 3 corners.

    ``speed_limit_kph`` caps speed inside it (None: no cap beyond the slope's).
    """

    name: str
    polygon: tuple[XY, ...]
    speed_limit_kph: float | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise InvalidOptions("a free zone needs a name", field="zones")
        what = f"zone {self.name!r}"
        object.__setattr__(self, "polygon", _finite_points(self.polygon, f"{what} polygon", 3))
        if self.speed_limit_kph is not None:
            object.__setattr__(self, "speed_limit_kph",
                               _positive(self.speed_limit_kph, f"{what} speed_limit_kph"))


@dataclass(frozen=True)
class RoadLayer:
    """A site's roads and free zones, and its rule for the ground outside them.

    Names are unique across roads and zones. An empty layer (no roads, no
    zones) means the site has no road network: the whole terrain is open, as
    before roads existed.
    """

    roads: tuple[Road, ...] = ()
    zones: tuple[FreeZone, ...] = ()
    off_road: Literal["forbid", "slow"] = "forbid"
    off_road_speed_kph: float = 10.0
    names: frozenset[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "roads", tuple(self.roads))
        object.__setattr__(self, "zones", tuple(self.zones))
        if self.off_road not in OFF_ROAD_RULES:
            raise InvalidOptions(f"off_road must be one of {', '.join(OFF_ROAD_RULES)}, got "
                                 f"{self.off_road!r}", field="off_road")
        object.__setattr__(self, "off_road_speed_kph",
                           _positive(self.off_road_speed_kph, "off_road_speed_kph"))
        seen: set[str] = set()
        items: tuple[Road | FreeZone, ...] = (*self.roads, *self.zones)
        for item in items:
            if item.name in seen:
                raise InvalidOptions(f"road or zone name {item.name!r} is used twice",
                                     field="roads")
            seen.add(item.name)
        object.__setattr__(self, "names", frozenset(seen))

    def fingerprint(self) -> bytes:
        """Stable bytes of everything in the layer (for a terrain's version)."""
        return json.dumps([[dataclasses.astuple(r) for r in self.roads],
                           [dataclasses.astuple(z) for z in self.zones],
                           self.off_road, self.off_road_speed_kph]).encode()

    @property
    def empty(self) -> bool:
        """No roads and no zones: the site has no road network."""
        return not self.roads and not self.zones

    def road(self, name: str) -> Road:
        for r in self.roads:
            if r.name == name:
                return r
        raise KeyError(name)


@dataclass(frozen=True, eq=False)
class RoadRaster:
    """A road layer on a terrain's grid (all arrays ``terrain.shape``, read-only).

    ``allowed``: on a road or in a free zone (a cell counts when its centre lies
    within half the road's width of the centreline, or inside the zone's
    polygon); ``road``: index into ``layer.roads`` of the road a cell lies on
    (-1 none; where roads overlap, the one with the lower limit); ``zone``: index
    into ``layer.zones`` (-1 none); ``speed_cap``: m/s (``inf`` where none): the
    road's limit, the zone's, and off road ``off_road_speed_kph`` when the rule
    is ``slow``. A cell both on a road and in a zone takes the lower cap.
    """

    layer: RoadLayer
    allowed: NDArray[np.bool_]
    road: NDArray[np.int16]
    zone: NDArray[np.int16]
    speed_cap: NDArray[np.float32]


def _cell_centres(terrain: Terrain, bounds: tuple[float, float, float, float]
                  ) -> tuple[tuple[slice, slice], NDArray[np.float64], NDArray[np.float64]]:
    """The window of cells whose centres may lie in ``bounds`` and the centres' x, y."""
    x0, y0, x1, y1 = bounds
    ox, oy = terrain.origin
    c0 = max(0, math.floor((x0 - ox) / terrain.cell_x))
    c1 = min(terrain.cols - 1, math.ceil((x1 - ox) / terrain.cell_x))
    r0 = max(0, math.floor((y0 - oy) / terrain.cell_y))
    r1 = min(terrain.rows - 1, math.ceil((y1 - oy) / terrain.cell_y))
    if c0 > c1 or r0 > r1:
        return (slice(0, 0), slice(0, 0)), np.empty((0, 0)), np.empty((0, 0))
    cols = ox + np.arange(c0, c1 + 1) * terrain.cell_x
    rows = oy + np.arange(r0, r1 + 1) * terrain.cell_y
    xs, ys = np.meshgrid(cols, rows)
    return (slice(r0, r1 + 1), slice(c0, c1 + 1)), xs, ys


def road_polygon(road: Road) -> shapely.Polygon:
    """The ground a road covers: its centreline widened by half its width (round ends)."""
    return shapely.LineString(road.points).buffer(road.width_m / 2.0)


def rasterise(terrain: Terrain, layer: RoadLayer) -> RoadRaster:
    """Put ``layer`` on ``terrain``'s grid (vectorised: shapely's ``contains_xy`` per window).

    Boundary rule: a cell belongs to a road or zone when its centre lies inside
    or on the outline (shapely's ``covers``); so a route's points, which are
    cell centres or lie between allowed centres, can stand up to half a cell
    outside the surveyed outline.
    """
    shape = terrain.shape
    road = np.full(shape, -1, dtype=np.int16)
    zone = np.full(shape, -1, dtype=np.int16)
    cap = np.full(shape, np.inf, dtype=np.float32)
    # lower limits win where roads overlap: paint the fastest first
    order = sorted(range(len(layer.roads)), key=lambda i: -layer.roads[i].speed_limit_kph)
    for i in order:
        r = layer.roads[i]
        poly = road_polygon(r)
        shapely.prepare(poly)
        win, xs, ys = _cell_centres(terrain, poly.bounds)
        inside = shapely.intersects_xy(poly, xs, ys)
        road[win][inside] = i
        cap[win][inside] = np.minimum(cap[win][inside], np.float32(r.speed_limit_mps))
    for i, zn in enumerate(layer.zones):
        poly = shapely.Polygon(zn.polygon)
        if not poly.is_valid:
            raise InvalidOptions(f"zone {zn.name!r}: its polygon crosses itself",
                                 field=f"zone {zn.name!r} polygon")
        shapely.prepare(poly)
        win, xs, ys = _cell_centres(terrain, poly.bounds)
        inside = shapely.intersects_xy(poly, xs, ys)
        zone[win][inside] = i
        if zn.speed_limit_kph is not None:
            cap[win][inside] = np.minimum(cap[win][inside], np.float32(kph(zn.speed_limit_kph)))
    allowed = (road >= 0) | (zone >= 0)
    if layer.off_road == "slow":
        cap[~allowed] = np.float32(kph(layer.off_road_speed_kph))
    for a in (allowed, road, zone, cap):
        a.setflags(write=False)
    return RoadRaster(layer=layer, allowed=allowed, road=road, zone=zone, speed_cap=cap)


def apply_roads(terrain: Terrain, layer: RoadLayer) -> Terrain:
    """``terrain`` with ``layer`` applied: speed caps set, and off-road ground blocked if forbidden.

    Forbidden ground is also the terrain's ``off_limits``: a terrain edit that
    unblocks a region (reopening a closed road) never opens it.

    An empty layer returns ``terrain`` itself (a site without roads behaves as
    before). Raises :class:`~planner.errors.TerrainError` if a named location
    lies off the roads and zones where off-road ground is forbidden.
    """
    if layer.empty:
        return terrain
    raster = rasterise(terrain, layer)
    blocked = terrain.blocked
    if layer.off_road == "forbid":
        off = [n for n, (c, r) in terrain.locations.items() if not raster.allowed[r, c]]
        if off:
            raise TerrainError(f"location(s) {', '.join(sorted(off))} lie off every road and "
                               f"free zone, where off-road ground is forbidden")
        blocked = terrain.blocked | ~raster.allowed
    off_limits = ~raster.allowed if layer.off_road == "forbid" else None
    cap = raster.speed_cap if np.isfinite(raster.speed_cap).any() else None
    return terrain.replace(blocked=blocked, speed_cap=cap, off_limits=off_limits, roads=layer)


def cells_under(terrain: Terrain, p0: NDArray[np.float64], p1: NDArray[np.float64]
                ) -> NDArray[np.int64]:
    """The cells ``(col, row)`` under the segment ``p0``-``p1``, in order, each once in a row.

    The segment's ends and the midpoints of ``2**k`` equal pieces (at most an
    eighth of a cell long) are each taken to the cell whose centre is
    nearest. Between two cell centres this never samples a cell corner
    exactly, so a diagonal move's trace is its two cells.
    """
    step = min(terrain.cell_x, terrain.cell_y) / 8.0
    pieces = 1 << max(0, math.ceil(math.log2(max(float(np.hypot(*(p1 - p0))) / step, 1.0))))
    s = np.concatenate([[0.0], (np.arange(pieces) + 0.5) / pieces, [1.0]])[:, None]
    xy = p0[None, :] + s * (p1 - p0)[None, :]
    c = np.floor((xy[:, 0] - terrain.origin[0]) / terrain.cell_x + 0.5).astype(np.int64)
    r = np.floor((xy[:, 1] - terrain.origin[1]) / terrain.cell_y + 0.5).astype(np.int64)
    cells = np.stack([c, r], axis=1)
    keep = np.ones(len(cells), dtype=bool)
    keep[1:] = np.any(cells[1:] != cells[:-1], axis=1)
    return cells[keep]
