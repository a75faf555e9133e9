"""What a truck's route occupies on the road network: lanes, single lanes, junctions.

A :class:`TrafficMap` is built from a site's road graph
(:func:`planner.road_graph.road_graph`) and road layer; :meth:`TrafficMap.itinerary`
cuts a route's polyline into :class:`Span` s, each the stretch of the route (in
metres along it, 3-D, as the trucks measure it) that uses one resource:

``("lane", segment_id, direction)``
    one direction of a two-lane segment (``direction`` +1: the way the road's
    points run, -1: against it);
``("single", segment_id)``
    a single-lane segment, whichever way (the span's ``direction`` says which);
``("junction", node)``
    the area within :attr:`TrafficMap.junction_radius` of a junction node, and
    where the corridors of its roads overlap next to it (a shallow merge runs
    long), widened by the margin (:attr:`TrafficMap.junction_area`);
``None``
    anything else: a free zone (loading areas, dumps, the park: the fleet's
    station queues manage them), or off-road ground.

A polyline step belongs to the resource under its midpoint: inside a free zone
first, then within a junction's radius, then on the segment of the step before
while within its half width plus :data:`ON_ROAD_SLACK_M` (a drivable polyline
cuts corners inside the road's width; a road close beside another keeps its
trucks), else on the nearest centreline within that distance. Caveat: a route
that runs along a road for less than a step is not seen on it.
"""

from __future__ import annotations

import itertools
import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray

from planner.roads import RoadLayer, road_polygon

__all__ = ["ON_ROAD_SLACK_M", "Resource", "Span", "TrafficMap"]

ON_ROAD_SLACK_M = 2.0
"""How far beyond a road's half width a polyline point still counts as on it (m)."""

Resource = tuple[Any, ...]
"""``("lane", segment_id, +1|-1)``, ``("single", segment_id)`` or ``("junction", node)``."""


@dataclass(frozen=True)
class Span:
    """A stretch ``[s0, s1]`` of a route (metres along it) on one resource (None: none).

    On a segment, ``direction`` is +1 when the route drives the way the road's
    points run, -1 against, and ``at_s``/``at_a`` sample the route's positions
    (metres along it) against their projections on the segment's centreline
    (metres from its first point, times ``direction``: never decreasing), at
    the route's waypoints in the span.
    """

    s0: float
    s1: float
    resource: Resource | None
    direction: int = 0
    at_s: tuple[float, ...] = ()
    at_a: tuple[float, ...] = ()

    @property
    def mutex(self) -> bool:
        """Held by one truck (a junction) or one direction (a single lane) at a time."""
        return self.resource is not None and self.resource[0] in ("junction", "single")

    def along(self, s: float) -> float:
        """The lane position (centreline metres times ``direction``) at route position ``s``."""
        return _interp(s, self.at_s, self.at_a) if self.at_s else 0.0

    def route_at(self, a: float) -> float:
        """The route position at lane position ``a`` (the inverse of :meth:`along`; clipped to
        the span)."""
        return _interp(a, self.at_a, self.at_s) if self.at_s else self.s0

    @property
    def lane(self) -> tuple[Resource, int] | None:
        """The lane the span drives (a single lane counts per direction), or None."""
        if self.resource is None or self.resource[0] == "junction":
            return None
        return self.resource, self.direction


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """``numpy.interp(x, xs, ys)`` for one point, on Python floats (the manager's hot path:
    about 20 times faster than numpy for a scalar)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect_right(xs, x) - 1  # xs[j] <= x < xs[j + 1]
    x0, x1 = xs[j], xs[j + 1]
    return ys[j] + (ys[j + 1] - ys[j]) * (x - x0) / (x1 - x0)


@dataclass(frozen=True)
class _Segment:
    segment_id: str
    line: shapely.LineString
    half_width: float
    lanes: int


class TrafficMap:
    """The resources of a road network, and the spans a route takes of them.

    ``junction_margin_m`` widens each junction's area beyond the half width of
    the widest road through it.
    """

    def __init__(self, graph: nx.DiGraph, layer: RoadLayer, *,
                 junction_margin_m: float = 5.0) -> None:
        widths = {r.name: r.width_m for r in layer.roads}
        segs: dict[str, _Segment] = {}
        for _u, _v, d in graph.edges(data=True):
            sid = d["segment_id"]
            if sid in segs:
                continue
            pts = np.asarray(d["points"])[:, :2]
            forward = d["one_way"] or _runs_with_road(pts, layer, d["road"])
            line = shapely.LineString(pts if forward else pts[::-1])
            segs[sid] = _Segment(sid, line, widths[d["road"]] / 2.0, int(d["lanes"]))
        self.segments: dict[str, _Segment] = segs
        self._ids = list(segs)
        self._tree = shapely.STRtree([s.line for s in segs.values()])
        self.junctions: dict[Any, tuple[float, float]] = {
            n: tuple(a["xy"]) for n, a in graph.nodes(data=True) if a["kind"] == "junction"}
        self.junction_radius: dict[Any, float] = {
            n: max(widths[r] for r in graph.nodes[n]["roads"]) / 2.0 + junction_margin_m
            for n in self.junctions}
        corridors = {r.name: road_polygon(r) for r in layer.roads}
        self.junction_area: dict[Any, shapely.Geometry] = {}
        for n, (jx, jy) in self.junctions.items():
            circle = shapely.Point(jx, jy).buffer(self.junction_radius[n])
            roads = graph.nodes[n]["roads"]
            overlaps = [corridors[a].intersection(corridors[b])
                        for a, b in itertools.combinations(roads, 2)]
            # where the roads' corridors overlap next to the node (a shallow merge runs
            # long): one truck at a time there too
            near = [g for o in overlaps for g in getattr(o, "geoms", [o])
                    if not g.is_empty and g.intersects(circle)]
            self.junction_area[n] = shapely.union_all(
                [circle, *(g.buffer(junction_margin_m) for g in near)])
        self._zones = [shapely.Polygon(z.polygon) for z in layer.zones]
        self._zone_union = shapely.union_all(self._zones) if self._zones else None

    def lanes(self, segment_id: str) -> int:
        return self.segments[segment_id].lanes

    def _label(self, x: float, y: float, keep: str | None = None
               ) -> tuple[Resource | None, str | None]:
        """A point's zone (None, None), junction (resource, None) or segment (None, id); a
        route on segment ``keep`` stays on it while it is within its width (so a road
        running close beside another does not steal a few steps of it)."""
        pt = shapely.Point(x, y)
        if self._zone_union is not None and self._zone_union.covers(pt):
            return None, None
        for n, area in self.junction_area.items():
            if area.covers(pt):
                return ("junction", n), None
        if keep is not None:
            seg = self.segments[keep]
            if seg.line.distance(pt) <= seg.half_width + ON_ROAD_SLACK_M:
                return None, keep
        best, best_d = None, math.inf
        for k in self._tree.query(pt, predicate="dwithin",
                                  distance=max(s.half_width for s in self.segments.values())
                                  + ON_ROAD_SLACK_M):
            seg = self.segments[self._ids[int(k)]]
            d = seg.line.distance(pt)
            if d <= seg.half_width + ON_ROAD_SLACK_M and d < best_d:
                best, best_d = seg, d
        if best is None:
            return None, None
        return None, best.segment_id

    def itinerary(self, points: Sequence[Sequence[float]] | NDArray[np.float64]) -> list[Span]:
        """The spans of a route through ``points`` (``(n, 3)`` world x, y, z), in order.

        Consecutive steps on one resource make one span; the spans cover
        ``[0, length]`` without gaps.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) < 2:
            return [Span(0.0, 0.0, None)]
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(step)])
        spans: list[Span] = []
        sid_before: str | None = None
        for k in range(len(p) - 1):
            mx, my = (p[k, 0] + p[k + 1, 0]) / 2.0, (p[k, 1] + p[k + 1, 1]) / 2.0
            res, sid = self._label(mx, my, keep=sid_before)
            sid_before = sid if res is None else None
            a0 = a1 = 0.0
            direction = 0
            if sid is not None:
                line = self.segments[sid].line
                a0 = float(line.project(shapely.Point(p[k, 0], p[k, 1])))
                a1 = float(line.project(shapely.Point(p[k + 1, 0], p[k + 1, 1])))
                direction = 1 if a1 >= a0 else -1
                res = (("single", sid) if self.segments[sid].lanes == 1
                       else ("lane", sid, direction))
            last = spans[-1] if spans else None
            if last is not None and last.resource == res and (
                    res is None or res[0] != "single" or last.direction == direction):
                at_a = last.at_a
                if sid is not None:  # lane positions never go back along a span
                    at_a = (*at_a, max(at_a[-1], a1 * last.direction))
                spans[-1] = Span(last.s0, float(s[k + 1]), res, last.direction,
                                 (*last.at_s, float(s[k + 1])) if sid is not None else (),
                                 at_a)
            else:
                samples = ((float(s[k]), float(s[k + 1])), (a0 * direction,
                           max(a0 * direction, a1 * direction))) if sid is not None else ((), ())
                spans.append(Span(float(s[k]), float(s[k + 1]), res, direction, *samples))
        return spans


def _runs_with_road(pts: NDArray[np.float64], layer: RoadLayer, road: str) -> bool:
    """Whether an edge's points run the way its road's points do (the segment's +1)."""
    r = next(r for r in layer.roads if r.name == road)
    line = shapely.LineString(r.points)
    return float(line.project(shapely.Point(pts[-1]))) >= float(line.project(
        shapely.Point(pts[0])))
