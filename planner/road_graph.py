"""The haul-road network as a graph (networkx), and routes that keep to the roads.

:func:`road_graph` turns a :class:`~planner.roads.RoadLayer`'s centre polylines
into a :class:`networkx.DiGraph` of junctions and road segments, each segment
timed per truck profile with the planner's one speed rule
(:meth:`~planner.vehicle.VehicleProfile.speed_mps`, capped by the road's limit
and the terrain's speed caps). :func:`plan_on_roads` answers a route query the
way a dispatcher thinks of it (drive to the road, follow the network, leave
it at the destination) and returns an ordinary
:class:`~planner.search.PlanResult` (``method="roads"``) whose cells form a
legal 8-connected grid route. :func:`travel_time_matrix` tabulates the same
times among named places.

The graph
---------
Nodes are integers (in the order they are found) with attributes

``xy``
    world ``(x, y)`` in metres;
``z``
    terrain elevation there (bilinear between cell centres);
``kind``
    ``"junction"`` (on two or more roads: a crossing, a road's end snapped onto
    another road, two roads meeting end to end), ``"end"`` (a road's end on no
    other road) or ``"via"`` (a point added half way along a segment only so
    that the DiGraph can hold two segments joining the same two nodes; a loop
    from a node back to itself gets two, at its thirds);
``zones``
    names of the free zones whose polygon covers ``xy`` (layer order);
``roads``
    names of the roads through the node.

Each edge ``u -> v`` is the piece of one road between two consecutive nodes on
it, driven from ``u`` to ``v`` (a two-way road has both directions, a one-way
road only the direction from its first point to its last). Attributes:
``segment_id`` (``f"{road}:{k}"``, ``k`` counting the road's pieces from its
first point; both directions share it), ``road``, ``points`` (read-only
``(m, 3)`` world ``(x, y, z)`` samples in the edge's direction, at most one cell
apart, ``z`` bilinear from the terrain), ``length_m`` (3-D, of those samples),
``grade_pct`` (largest ``|dz| / horizontal`` between the centres of the
distinct cells the samples fall in, %: the ground a grid route along the road
sees, not the interpolated heights, which read a centreline that cuts a bench
crest by a few metres as a face), ``mean_grade_pct`` (horizontal-length-weighted
mean of that ``|grade|``, %), ``rise_m`` (``z`` at ``v`` minus ``z`` at ``u``),
``cells`` (read-only ``(k, 2)`` ``(col, row)``: the distinct cells under the
centreline in the edge's direction, :func:`~planner.roads.cells_under`),
``lanes``, ``speed_limit_mps``, ``one_way``, ``blocked`` (one of those cells is
blocked) and ``travel_s``: ``{profile.name: seconds}``, the sum
over the steps between those cells' centres of ``3-D step /
profile.speed_mps(dz / horizontal, min(road limit, speed caps of the step's two
cells))`` (so about :func:`~planner.search.path_metrics` of the cells a road
route drives); ``inf`` where the segment is blocked or steeper than the
profile's grade limit somewhere. ``graph.graph`` holds ``terrain_version``
(the terrain the graph was built on), ``profiles`` (their names) and
``sample_m`` (the sample spacing).

Caveats
-------
- A road's end that lies within half the width of another road (measured to
  that road's centreline) is moved onto that centreline (its nearest point)
  and the other road is split there: two parallel roads closer than half a
  width are joined at their ends whether or not the site means it. Ends are
  snapped one at a time in layer order, each against the geometry as already
  snapped, so two ends near each other meet in one node.
- Crossings are found between different roads only; a road crossing itself
  makes no junction. Where two roads overlap along a stretch, the overlap's
  two ends become junctions and each road keeps its own segments.
- Nodes closer than 1 cm are one node.
- Elevations and grades are the terrain's along the centreline (bilinear),
  which is smooth; a grid route along the same road (:func:`plan_on_roads`)
  steps from cell centre to cell centre and can show slightly different
  grades and times.
- A segment with a centreline sample in a blocked cell is ``blocked`` and
  never used (``travel_s`` inf): a closure, or a rock on the centreline,
  closes the whole segment even where the road is wide enough to pass it.
  A road narrower than a cell's diagonal may have centreline samples whose
  nearest cell is off the road (blocked on a ``forbid`` layer), and so be
  closed too.
- Speeds are those of the speed rule alone (no acceleration, no braking
  before junctions), as everywhere in the planner.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import replace
from itertools import pairwise
from typing import Any, cast

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.ops import substring

from planner.errors import GoalBlocked, InvalidOptions, StartBlocked, Unreachable
from planner.graph import DIRECTIONS, MoveGraph, move_graph
from planner.roads import RoadLayer, cells_under
from planner.search import (
    PlanOptions,
    PlanResult,
    Point,
    path_metrics,
    plan,
    resolve_point,
    route_arrays,
    step_limits,
)
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = ["ACCESS_FACTOR", "NEAREST_NODES", "NODE_KINDS", "NODE_TOL_M", "plan_on_roads",
           "road_graph", "travel_time_matrix"]

NEAREST_NODES = 4
"""How many road nodes (nearest by straight-line distance) are tried as entry or exit."""

ACCESS_FACTOR = 2.0
"""A node is an entry or exit candidate only within ``ACCESS_FACTOR`` times the distance
to the nearest node, plus one cell diagonal (see :func:`plan_on_roads`)."""

NODE_TOL_M = 0.01
"""Points closer than this (metres) are one node."""

NODE_KINDS: tuple[str, ...] = ("junction", "end", "via")

XY = tuple[float, float]
_DIR_INDEX = {d: k for k, d in enumerate(DIRECTIONS)}


# -- geometry helpers -------------------------------------------------------------------


def _nearest_cells(terrain: Terrain, x: NDArray[np.float64], y: NDArray[np.float64]
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``(cols, rows)`` of the cells whose centres are nearest, clamped onto the grid."""
    c = np.floor((np.asarray(x) - terrain.origin[0]) / terrain.cell_x + 0.5).astype(np.int64)
    r = np.floor((np.asarray(y) - terrain.origin[1]) / terrain.cell_y + 0.5).astype(np.int64)
    return np.clip(c, 0, terrain.cols - 1), np.clip(r, 0, terrain.rows - 1)


def _cell_of(terrain: Terrain, xy: XY) -> Cell:
    c, r = _nearest_cells(terrain, np.array([xy[0]]), np.array([xy[1]]))
    return int(c[0]), int(r[0])


def _bilinear_z(terrain: Terrain, x: NDArray[np.float64],
                y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Elevation between cell centres, bilinear (clamped to the outermost centres)."""
    fc = np.clip((np.asarray(x) - terrain.origin[0]) / terrain.cell_x, 0.0, terrain.cols - 1)
    fr = np.clip((np.asarray(y) - terrain.origin[1]) / terrain.cell_y, 0.0, terrain.rows - 1)
    c0 = np.minimum(np.floor(fc).astype(np.int64), max(terrain.cols - 2, 0))
    r0 = np.minimum(np.floor(fr).astype(np.int64), max(terrain.rows - 2, 0))
    c1 = np.minimum(c0 + 1, terrain.cols - 1)
    r1 = np.minimum(r0 + 1, terrain.rows - 1)
    tc, tr = fc - c0, fr - r0
    z = terrain.z
    return ((z[r0, c0] * (1 - tc) + z[r0, c1] * tc) * (1 - tr)
            + (z[r1, c0] * (1 - tc) + z[r1, c1] * tc) * tr)


def _resample(coords: Sequence[XY], step: float) -> NDArray[np.float64]:
    """``(m, 2)`` points along a polyline, its vertices kept, at most ``step`` apart."""
    out = [np.asarray(coords[0], dtype=np.float64)[None, :]]
    for a, b in pairwise(coords):
        pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        length = float(np.hypot(*(pb - pa)))
        if length < 1e-9:
            continue
        n = max(1, math.ceil(length / step - 1e-9))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(pa + (pb - pa) * t)
    return np.concatenate(out)


def _points_of(geom: Any) -> Iterator[XY]:
    """The junction points of an intersection: points, and the ends of overlaps."""
    if geom.is_empty:
        return
    kind = geom.geom_type
    if kind == "Point":
        yield (float(geom.x), float(geom.y))
    elif kind in ("LineString", "LinearRing"):
        cs = list(geom.coords)
        yield (float(cs[0][0]), float(cs[0][1]))
        yield (float(cs[-1][0]), float(cs[-1][1]))
    else:  # Multi* or GeometryCollection
        for part in geom.geoms:
            yield from _points_of(part)


class _Nodes:
    """Node positions, merged within a tolerance (a hash grid of tolerance-sized buckets)."""

    def __init__(self, tol: float) -> None:
        self.tol = tol
        self.xy: list[XY] = []
        self.kind: list[str] = []
        self._grid: dict[tuple[int, int], list[int]] = {}

    def id(self, xy: XY, kind: str = "end") -> int:
        kx, ky = math.floor(xy[0] / self.tol), math.floor(xy[1] / self.tol)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for n in self._grid.get((kx + dx, ky + dy), ()):
                    ox, oy = self.xy[n]
                    if math.hypot(ox - xy[0], oy - xy[1]) <= self.tol:
                        return n
        self.xy.append((float(xy[0]), float(xy[1])))
        self.kind.append(kind)
        self._grid.setdefault((kx, ky), []).append(len(self.xy) - 1)
        return len(self.xy) - 1


def _check_on_grid(terrain: Terrain, layer: RoadLayer) -> None:
    xmin, xmax, ymin, ymax = terrain.extent
    for road in layer.roads:
        for x, y in road.points:
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise InvalidOptions(
                    f"road {road.name!r} leaves the grid: point ({x:g}, {y:g}) m lies outside "
                    f"x {xmin:g}..{xmax:g}, y {ymin:g}..{ymax:g}", field=f"road {road.name!r}")


def _snap_ends(layer: RoadLayer, tol: float) -> tuple[list[list[XY]], list[tuple[int, XY]]]:
    """Each road's vertices with its ends snapped onto nearby roads, and the snap points."""
    roads = layer.roads
    coords: list[list[XY]] = [list(r.points) for r in roads]
    snaps: list[tuple[int, XY]] = []
    if len(roads) < 2:
        return coords, snaps
    half = [r.width_m / 2.0 for r in roads]
    tree = shapely.STRtree([shapely.LineString(c) for c in coords])
    # an end moves by at most one half width, so the original bounds are off by no more
    reach = 2.0 * max(half) + tol
    for i in range(len(roads)):
        for end in (0, -1):
            e = shapely.Point(coords[i][end])
            best: tuple[float, int, shapely.LineString] | None = None
            for j in tree.query(e, predicate="dwithin", distance=reach).tolist():
                if j == i:
                    continue
                line = shapely.LineString(coords[j])
                d = float(line.distance(e))
                if d <= half[j] + 1e-9 and (best is None or d < best[0]):
                    best = (d, j, line)
            if best is None:
                continue
            _, j, line = best
            p = line.interpolate(line.project(e))
            coords[i][end] = (float(p.x), float(p.y))
            snaps.append((j, (float(p.x), float(p.y))))
    return coords, snaps


def _pieces(layer: RoadLayer, coords: list[list[XY]], snaps: list[tuple[int, XY]],
            nodes: _Nodes) -> list[list[tuple[int, int, list[XY]]]]:
    """Per road, its pieces ``(u, v, vertices)`` between consecutive nodes, in road order."""
    lines = [shapely.LineString(c) for c in coords]
    cuts: list[list[XY]] = [[c[0], c[-1]] for c in coords]
    for j, p in snaps:
        cuts[j].append(p)
    if len(lines) > 1:
        tree = shapely.STRtree(lines)
        hits = tree.query(lines, predicate="intersects")
        for a, b in zip(hits[0].tolist(), hits[1].tolist(), strict=True):
            if a < b:
                for p in _points_of(lines[a].intersection(lines[b])):
                    cuts[a].append(p)
                    cuts[b].append(p)
    used: set[frozenset[int]] = set()
    out: list[list[tuple[int, int, list[XY]]]] = []
    for i, line in enumerate(lines):
        total = float(line.length)
        at = sorted((min(max(float(line.project(shapely.Point(p))), 0.0), total), nodes.id(p))
                    for p in cuts[i])
        # the ends are where the line starts and stops, whatever project() says of a loop
        at = [(0.0, nodes.id(coords[i][0]))] + [a for a in at if 0.0 < a[0] < total] + [
            (total, nodes.id(coords[i][-1]))]
        kept: list[tuple[float, int]] = [at[0]]
        for d, n in at[1:]:
            # a node again further on is a loop back to it; nearer, the same cut twice
            if n != kept[-1][1] or d - kept[-1][0] > nodes.tol:
                kept.append((d, n))
        pieces: list[tuple[int, int, list[XY]]] = []
        for (d0, u), (d1, v) in pairwise(kept):
            if u == v or frozenset((u, v)) in used:
                # a DiGraph holds one edge a direction between two nodes: split with via
                # nodes (two for a loop, so that its halves do not join the same pair)
                parts = 3 if u == v else 2
                cut = [(d0, u)]
                for q in range(1, parts):
                    dq = d0 + (d1 - d0) * q / parts
                    p = line.interpolate(dq)
                    cut.append((dq, nodes.id((float(p.x), float(p.y)), kind="via")))
                cut.append((d1, v))
            else:
                cut = [(d0, u), (d1, v)]
            for (a0, x0), (a1, x1) in pairwise(cut):
                part: list[XY] = [(float(x), float(y))
                                  for x, y, *_ in substring(line, a0, a1).coords]
                part[0], part[-1] = nodes.xy[x0], nodes.xy[x1]
                pieces.append((x0, x1, part))
                used.add(frozenset((x0, x1)))
        out.append(pieces)
    return out


# -- the graph ------------------------------------------------------------------------


def road_graph(terrain: Terrain, layer: RoadLayer,
               profiles: Sequence[VehicleProfile]) -> nx.DiGraph:
    """The road network of ``layer`` on ``terrain`` as a :class:`networkx.DiGraph`.

    See the module docstring for the nodes, edges, attributes and caveats.
    ``terrain`` should be the one routes are planned on, i.e. with the layer
    applied (:func:`planner.roads.apply_roads`), so the speed caps of
    overlapping roads and zones count; its version is recorded in
    ``graph.graph["terrain_version"]``.

    Raises
    ------
    InvalidOptions
        A road leaves the grid (a vertex outside the terrain's extent; the
        message names the road), or two profiles share a name.

    >>> import numpy as np
    >>> from planner.roads import Road, RoadLayer
    >>> t = Terrain(np.zeros((50, 50)), cell_x=4.0, cell_y=4.0)
    >>> g = road_graph(t, RoadLayer(roads=(Road("a", ((8, 100), (188, 100))),
    ...                                    Road("b", ((100, 8), (100, 188))))), [VehicleProfile()])
    >>> g.number_of_nodes(), g.number_of_edges(), [g.nodes[n]["xy"] for n in g
    ...                                             if g.nodes[n]["kind"] == "junction"]
    (5, 8, [(100.0, 100.0)])
    """
    names = [p.name for p in profiles]
    if len(set(names)) != len(names):
        raise InvalidOptions(f"profiles need distinct names, got {names}", field="profiles")
    _check_on_grid(terrain, layer)
    step = min(terrain.cell_x, terrain.cell_y)
    g = nx.DiGraph(terrain_version=terrain.version, profiles=tuple(names), sample_m=step)
    nodes = _Nodes(NODE_TOL_M)
    coords, snaps = _snap_ends(layer, NODE_TOL_M)
    pieces = _pieces(layer, coords, snaps, nodes)
    on_roads: list[list[str]] = [[] for _ in nodes.xy]
    for road, road_pieces in zip(layer.roads, pieces, strict=True):
        for u, v, _ in road_pieces:
            for n in (u, v):
                if road.name not in on_roads[n]:
                    on_roads[n].append(road.name)
    zone_polys = [(zn.name, shapely.Polygon(zn.polygon)) for zn in layer.zones]
    used_nodes = sorted({n for rp in pieces for u, v, _ in rp for n in (u, v)})
    for n in used_nodes:
        x, y = nodes.xy[n]
        pt = shapely.Point(x, y)
        kind = "via" if nodes.kind[n] == "via" else (
            "junction" if len(on_roads[n]) >= 2 else "end")
        g.add_node(n, xy=(x, y), z=float(_bilinear_z(terrain, np.array([x]), np.array([y]))[0]),
                   kind=kind, zones=tuple(name for name, poly in zone_polys if poly.covers(pt)),
                   roads=tuple(on_roads[n]))
    for road, road_pieces in zip(layer.roads, pieces, strict=True):
        for k, (u, v, verts) in enumerate(road_pieces):
            attrs = _segment(terrain, road.speed_limit_mps, verts, step, profiles)
            attrs.update(segment_id=f"{road.name}:{k}", road=road.name, lanes=road.lanes,
                         speed_limit_mps=road.speed_limit_mps, one_way=road.one_way)
            g.add_edge(u, v, **attrs)
            if not road.one_way:
                back = dict(attrs)
                pts = np.ascontiguousarray(attrs["points"][::-1])
                pts.setflags(write=False)
                cells = np.ascontiguousarray(attrs["cells"][::-1])
                cells.setflags(write=False)
                back.update(points=pts, cells=cells, rise_m=-attrs["rise_m"])
                g.add_edge(v, u, **back)
    return g


def _segment(terrain: Terrain, limit_mps: float, verts: Sequence[XY], step: float,
             profiles: Sequence[VehicleProfile]) -> dict[str, Any]:
    """Geometry, grades and per-profile travel times of one piece, in its vertices' order."""
    xy = _resample(verts, step)
    z = _bilinear_z(terrain, xy[:, 0], xy[:, 1])
    pts = np.column_stack([xy, z])
    pts.setflags(write=False)
    # grades, times and passability on the centreline's cells, centre to centre: the ground
    # the grid moves (and so plan_on_roads's cells) see; interpolated heights between a
    # bench's centre and the next bench's would read a simplified centreline that clips a
    # crest as a face (cells_under never samples a cell corner, so a diagonal stays one move)
    v = np.asarray(verts, dtype=np.float64)
    chain = np.concatenate([cells_under(terrain, a, b)[1 if k else 0:]
                            for k, (a, b) in enumerate(pairwise(v))])
    keep = np.concatenate([[True], np.any(chain[1:] != chain[:-1], axis=1)])
    cols, rows = chain[keep, 0], chain[keep, 1]
    blocked = bool(terrain.blocked[rows, cols].any())
    cx = terrain.origin[0] + cols * terrain.cell_x
    cy = terrain.origin[1] + rows * terrain.cell_y
    cz = terrain.z[rows, cols]
    horiz = np.hypot(np.diff(cx), np.diff(cy))
    dz = np.diff(cz)
    step3 = np.sqrt(horiz * horiz + dz * dz)
    grade = np.divide(dz, horiz, out=np.zeros_like(dz), where=horiz > 0)
    cap = np.full(len(horiz), limit_mps)
    if terrain.speed_cap is not None:
        cell_cap = terrain.speed_cap[rows, cols].astype(np.float64)
        cap = np.minimum(cap, np.minimum(cell_cap[:-1], cell_cap[1:]))
    steepest = float(np.abs(grade).max()) if len(grade) else 0.0
    length_xy = float(horiz.sum())
    travel: dict[str, float] = {}
    for p in profiles:
        if blocked or steepest > p.grade_limit + 1e-12:
            travel[p.name] = math.inf
        else:
            travel[p.name] = float(np.sum(step3 / np.asarray(p.speed_mps(grade, cap))))
    length_3d = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))  # the centreline's
    cells = np.column_stack([cols, rows])
    cells.setflags(write=False)
    return {"points": pts, "cells": cells, "length_m": length_3d, "grade_pct": steepest * 100.0,
            "mean_grade_pct": (float(np.sum(np.abs(grade) * horiz)) / length_xy * 100.0
                               if length_xy > 0 else 0.0),
            "rise_m": float(z[-1] - z[0]), "blocked": blocked, "travel_s": travel}


# -- routes on the roads ----------------------------------------------------------------


def _weight(name: str) -> Callable[[Any, Any, dict[str, Any]], float | None]:
    """networkx weight: the profile's travel time; None (edge hidden) where it is infinite."""
    def w(u: Any, v: Any, d: dict[str, Any]) -> float | None:
        t = d["travel_s"].get(name)
        return None if t is None or not math.isfinite(t) else float(t)
    return w


def _check_graph(graph: nx.DiGraph, terrain: Terrain, profile: VehicleProfile) -> None:
    built_on = graph.graph.get("terrain_version")
    if built_on != terrain.version:
        raise InvalidOptions(f"the road graph was built on terrain {built_on}, not on this one "
                             f"({terrain.version}); rebuild it with road_graph()", field="graph")
    if profile.name not in graph.graph.get("profiles", ()):
        built_for = ", ".join(graph.graph.get("profiles", ())) or "none"
        raise InvalidOptions(f"the road graph has no travel times for profile {profile.name!r}; "
                             f"it was built for {built_for}", field="profile")


def _leg_options(options: PlanOptions | None) -> PlanOptions:
    """The grid searches' options: the caller's connectivity and budget, always ``exact``."""
    if options is None:
        return PlanOptions(algorithm="exact")
    return replace(options, algorithm="exact", alpha=None)


class _Access:
    """Entry and exit choice on one graph for one profile, grid legs and Dijkstras cached
    for the call (a matrix reuses them across pairs)."""

    def __init__(self, terrain: Terrain, graph: nx.DiGraph, profile: VehicleProfile,
                 options: PlanOptions) -> None:
        self.terrain, self.graph, self.profile, self.options = terrain, graph, profile, options
        self.ids = list(graph.nodes)
        self.xy = np.array([graph.nodes[n]["xy"] for n in self.ids],
                           dtype=np.float64).reshape(-1, 2)
        self.cells = [_cell_of(terrain, (float(x), float(y))) for x, y in self.xy.tolist()]
        self.weight = _weight(profile.name)
        self.legs: dict[tuple[Cell, Cell], PlanResult | None] = {}
        self.road: dict[Any, dict[Any, float]] = {}

    def distances(self, cell: Cell) -> NDArray[np.float64]:
        x, y, _ = self.terrain.world(*cell)
        return np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)

    def nearest(self, cell: Cell) -> float:
        return float(self.distances(cell).min()) if self.ids else math.inf

    def candidates(self, here: Cell, there: Cell) -> list[int]:
        """Indices of the (up to) NEAREST_NODES nodes nearest to ``here`` among those
        within the access radius of ``here`` and nearer to it than to ``there``."""
        d_here, d_there = self.distances(here), self.distances(there)
        radius = ACCESS_FACTOR * float(d_here.min()) + math.hypot(self.terrain.cell_x,
                                                                  self.terrain.cell_y)
        pool = np.flatnonzero((d_here < d_there) & (d_here <= radius))
        if len(pool) == 0:
            pool = np.flatnonzero(d_here <= radius)
        return pool[np.argsort(d_here[pool], kind="stable")[:NEAREST_NODES]].tolist()

    def leg(self, a: Cell, b: Cell) -> PlanResult | None:
        """The exact grid route ``a -> b`` (None: a node's cell blocked, or unreachable)."""
        if (a, b) not in self.legs:
            try:
                self.legs[a, b] = plan(self.terrain, a, b, self.profile, self.options)
            except (StartBlocked, GoalBlocked, Unreachable):
                self.legs[a, b] = None
        return self.legs[a, b]

    def road_times(self, node: Any) -> dict[Any, float]:
        if node not in self.road:
            self.road[node] = nx.single_source_dijkstra_path_length(self.graph, node,
                                                                    weight=self.weight)
        return self.road[node]

    def choose(self, s: Cell, g: Cell
               ) -> tuple[tuple[float, int, int] | None, list[int], list[int], list[int],
                          list[int]]:
        """The best ``(seconds, entry index, exit index)`` or None, with the candidates
        tried and those whose grid legs exist, at the start and at the goal."""
        s_try, g_try = self.candidates(s, g), self.candidates(g, s)
        s_ok = [i for i in s_try if self.leg(s, self.cells[i]) is not None]
        g_ok = [i for i in g_try if self.leg(self.cells[i], g) is not None]
        best: tuple[float, int, int] | None = None
        for i in s_ok:
            dist = self.road_times(self.ids[i])
            t_in = cast(PlanResult, self.legs[s, self.cells[i]]).eta_s
            for j in g_ok:
                road = dist.get(self.ids[j])
                if road is None:
                    continue
                total = t_in + float(road) + cast(PlanResult, self.legs[self.cells[j], g]).eta_s
                if best is None or total < best[0]:
                    best = (total, i, j)
        return best, s_try, s_ok, g_try, g_ok


def _one_cell(terrain: Terrain, mg: MoveGraph, cell: Cell, profile: VehicleProfile,
              t0: float) -> PlanResult:
    cells, world = route_arrays(terrain, mg, np.array([mg.index(*cell)], dtype=np.int64))
    return PlanResult(path=cells, points=world, length_m=0.0, cost=0.0, eta_s=0.0,
                      max_grade_pct=0.0, nodes_expanded=0,
                      plan_ms=(time.perf_counter() - t0) * 1e3, algorithm="roads",
                      optimal=False, alpha=0.0, heuristic="elevation",
                      terrain_version=terrain.version, profile=profile.name, method="roads",
                      speed_limits=step_limits(terrain, cells))


def plan_on_roads(terrain: Terrain, graph: nx.DiGraph, start: Point, goal: Point,
                  profile: VehicleProfile, *, options: PlanOptions | None = None) -> PlanResult:
    """A route from ``start`` to ``goal`` that drives to the road network, along it, and off.

    Parameters
    ----------
    terrain
        The terrain ``graph`` was built on (with the road layer applied, so
        off-road ground is blocked where the layer forbids it).
    graph
        :func:`road_graph` of that terrain, with travel times for ``profile``.
    start, goal
        Cells ``(col, row)`` or location names.
    profile
        The truck and its load state.
    options
        Only ``connectivity`` and the budget (``max_expansions``,
        ``max_time_s``, each grid search on its own) are used; every grid
        search is ``exact``.

    Returns
    -------
    PlanResult
        ``method="roads"``, ``algorithm="roads"``, ``optimal=False``. The cells
        are: the exact grid route from ``start`` to the entry node's cell; each
        road segment's centreline samples turned into cells (nearest centre,
        repeats and blocked cells dropped, and any step that is not a legal
        move of the :class:`~planner.graph.MoveGraph` bridged by an exact grid
        route); the exact grid route from the exit node's cell to ``goal``.
        Length, cost, ETA and grade come from
        :func:`~planner.search.path_metrics` on those cells, so they describe
        the cells driven, not the centreline (the graph's ``travel_s``).
        ``nodes_expanded`` sums every grid search made.

    Notes
    -----
    Entry: the :data:`NEAREST_NODES` nodes nearest (straight line) to
    ``start`` among those within the access radius (:data:`ACCESS_FACTOR`
    times the distance to the nearest node, plus one cell diagonal) and
    strictly nearer to ``start`` than to ``goal`` (if none is, the radius
    alone); exit likewise at ``goal``. Of those, the pair minimising grid leg
    + road + grid leg time, the legs by exact grid search (``eta_s``), the
    road part by networkx's Dijkstra on ``travel_s[profile.name]``: at most
    ``4 + 4`` grid searches and 4 Dijkstras. The two restrictions keep the
    legs access legs: without them a node half way, or an exit node next to
    the start, could turn the whole trip into grid legs, which know nothing
    of one-way roads. A leg still drives along a road's cells (against its
    one-way direction, too) for the stretch to its node, and a place far
    along a segment from both its nodes enters at a node, not at the
    segment's nearest point.

    ``start == goal`` gives a one-cell route. When start and goal are nearer
    each other than either is to any node, or the graph has no nodes, the
    answer is the exact grid route of :func:`~planner.search.plan`
    (``method="search"``).

    Raises
    ------
    UnknownLocation, OutOfBounds, StartBlocked, GoalBlocked
        As :func:`~planner.search.plan`.
    InvalidOptions
        ``graph`` was built on another terrain version or without ``profile``.
    Unreachable
        No candidate node is reachable from ``start`` (or ``goal`` from one),
        the roads do not connect any entry to any exit (one-way roads, grades
        over the profile's limit, blocked segments), or a segment's cells
        cannot be joined by legal moves.
    BudgetExceeded
        A grid search hit the budget of ``options``.
    """
    t0 = time.perf_counter()
    opts = _leg_options(options)
    s = resolve_point(terrain, start, field="start")
    g = resolve_point(terrain, goal, field="goal")
    _check_graph(graph, terrain, profile)
    if terrain.blocked[s[1], s[0]]:
        raise StartBlocked(f"start cell {s} is blocked", field="start")
    if terrain.blocked[g[1], g[0]]:
        raise GoalBlocked(f"goal cell {g} is blocked", field="goal")
    mg = move_graph(terrain, profile.grade_limit, opts.connectivity)
    if s == g:
        return _one_cell(terrain, mg, s, profile, t0)
    acc = _Access(terrain, graph, profile, opts)
    sx, sy, _ = terrain.world(*s)
    gx, gy, _ = terrain.world(*g)
    if not acc.ids or math.hypot(gx - sx, gy - sy) < min(acc.nearest(s), acc.nearest(g)):
        return plan(terrain, s, g, profile, opts)
    best, s_try, s_ok, g_try, g_ok = acc.choose(s, g)
    if not s_ok:
        raise Unreachable(f"no road node is reachable from start {s}: tried the nodes at cells "
                          f"{', '.join(str(acc.cells[i]) for i in s_try)}", field="start")
    if not g_ok:
        raise Unreachable(f"goal {g} is reachable from no road node: tried the nodes at cells "
                          f"{', '.join(str(acc.cells[i]) for i in g_try)}", field="goal")
    if best is None:
        raise Unreachable(f"the roads connect none of the nodes near start {s} to any near goal "
                          f"{g} for profile {profile.name!r} (one-way roads, grades over "
                          f"{profile.grade_limit * 100:g} % or blocked segments)", field="goal")
    _, i, j = best
    u, v = acc.ids[i], acc.ids[j]
    leg_in = cast(PlanResult, acc.legs[s, acc.cells[i]])
    leg_out = cast(PlanResult, acc.legs[acc.cells[j], g])
    road_path = nx.shortest_path(graph, u, v, weight=acc.weight)
    # every grid search of this call, including the candidates not chosen
    expanded = [r.nodes_expanded for r in acc.legs.values() if r is not None]
    chain: list[Cell] = [(int(c[0]), int(c[1])) for c in leg_in.path.tolist()]
    for a, b in pairwise(road_path):
        edge = graph.edges[a, b]
        for c in edge["cells"].tolist():
            _extend(chain, (c[0], c[1]), terrain, mg, profile, opts, expanded,
                    edge["segment_id"])
    for c in leg_out.path.tolist():
        _extend(chain, (int(c[0]), int(c[1])), terrain, mg, profile, opts, expanded,
                "of the goal leg")
    cells, world = route_arrays(terrain, mg, np.array([mg.index(*c) for c in chain],
                                                      dtype=np.int64))
    length, cost, eta, max_grade = path_metrics(terrain, cells, profile)
    return PlanResult(path=cells, points=world, length_m=length, cost=cost, eta_s=eta,
                      max_grade_pct=max_grade, nodes_expanded=sum(expanded),
                      plan_ms=(time.perf_counter() - t0) * 1e3, algorithm="roads",
                      optimal=False, alpha=0.0, heuristic="elevation",
                      terrain_version=terrain.version, profile=profile.name, method="roads",
                      speed_limits=step_limits(terrain, cells))


def _legal(mg: MoveGraph, a: Cell, b: Cell) -> bool:
    k = _DIR_INDEX.get((b[1] - a[1], b[0] - a[0]))
    return k is not None and bool((int(mg.moves[mg.index(*a)]) >> k) & 1)


def _extend(chain: list[Cell], c: Cell, terrain: Terrain, mg: MoveGraph,
            profile: VehicleProfile, options: PlanOptions, expanded: list[int],
            what: str) -> None:
    """Append ``c`` to ``chain`` by a legal move, or by an exact grid bridge."""
    last = chain[-1]
    if c == last or terrain.blocked[c[1], c[0]]:
        return
    if _legal(mg, last, c):
        chain.append(c)
        return
    try:
        bridge = plan(terrain, last, c, profile, options)
    except Unreachable as exc:
        raise Unreachable(f"road segment {what}: no legal grid route from cell {last} to cell "
                          f"{c} on its centreline ({exc.message})", field="goal") from None
    expanded.append(bridge.nodes_expanded)
    chain.extend((int(x), int(y)) for x, y in bridge.path.tolist()[1:])


def travel_time_matrix(graph: nx.DiGraph, terrain: Terrain, places: Mapping[str, Cell],
                       profile: VehicleProfile, *, options: PlanOptions | None = None
                       ) -> dict[tuple[str, str], float]:
    """Travel times (s) over the roads between every ordered pair of ``places``.

    ``result[(a, b)]`` is the time :func:`plan_on_roads` minimises when it
    picks its entry and exit nodes: exact grid leg ``a -> entry`` (``eta_s``)
    + road time (networkx Dijkstra on ``travel_s[profile.name]``, along the
    centrelines) + exact grid leg ``exit -> b``, the same candidates and the
    same rule. ``plan_on_roads(...).eta_s`` times the cells of the route
    instead of the centrelines, so it may differ from the table by a few per
    cent. Pairs nearer each other than either is to any node get the exact
    grid route's ETA, as in :func:`plan_on_roads`; ``(a, a)`` is 0; ``inf``
    marks a pair without a route (a blocked place, roads that do not connect,
    a graph without nodes and no grid route).

    Grid legs and Dijkstras are cached for the call: ``n`` places cost at
    most ``8 n (n - 1)`` grid searches, usually far fewer. ``options`` as in
    :func:`plan_on_roads`.

    Raises
    ------
    OutOfBounds
        A place is not a cell on the grid.
    InvalidOptions
        ``graph`` was built on another terrain version or without ``profile``.
    BudgetExceeded
        A grid search hit the budget of ``options``.
    """
    _check_graph(graph, terrain, profile)
    opts = _leg_options(options)
    cells = {name: terrain.check_cell(c, field=f"places[{name!r}]") for name, c in places.items()}
    acc = _Access(terrain, graph, profile, opts)
    out: dict[tuple[str, str], float] = {}
    for a, ca in cells.items():
        for b, cb in cells.items():
            if a == b:
                out[a, b] = 0.0
                continue
            if terrain.blocked[ca[1], ca[0]] or terrain.blocked[cb[1], cb[0]]:
                out[a, b] = math.inf
                continue
            xa, ya, _ = terrain.world(*ca)
            xb, yb, _ = terrain.world(*cb)
            if ca == cb or not acc.ids or math.hypot(xb - xa, yb - ya) < min(
                    acc.nearest(ca), acc.nearest(cb)):
                r = acc.leg(ca, cb)
                out[a, b] = math.inf if r is None else r.eta_s
                continue
            best = acc.choose(ca, cb)[0]
            out[a, b] = math.inf if best is None else best[0]
    return out
