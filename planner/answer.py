"""``answer()``: plan a route with what the terrain's distance fields already know.

One entry in front of :func:`planner.plan` for callers that keep fields
(:func:`planner.fields.fields_of`), the dispatcher's planner pools above all:

- ``exact`` with a field at either endpoint: the route is read out of the field
  (``method="field"``), no search;
- ``exact`` with fields of the profile but none at an endpoint: A* with the
  fields as landmarks (``method="landmarks"``, :mod:`planner.landmarks`), exact;
- any other algorithm, or no fields: :func:`planner.plan` (``method="search"``),
  and where a field covers an endpoint the route carries the proven optimum
  (``optimal_cost``, so ``gap_pct`` says what the paper's ``improved`` costs
  against the best).

Then, with ``options.mode == "roads"`` on a terrain with roads, the route goes
over the road graph instead (:func:`planner.road_graph.plan_on_roads`, method
``"roads"``; the legs to the road network searched exactly), and with
``options.drivable`` the grid path becomes the polyline a truck steers
(:func:`drive`). Last, ``drive_eta_s`` is set: the time from standstill to
standstill on the route's points with the profile's acceleration and braking
(:func:`planner.motion.route_drive_s`; ``eta_s`` stays the cruise time the search
minimised).

Fields are looked up in the :class:`~planner.fields.FieldSet` of the terrain
object planned on, so a route is never read from a field of another terrain
version. The same errors as :func:`planner.plan`, in the same order.

>>> import numpy as np
>>> from planner.fields import build_fields
>>> t = Terrain(np.array([[0.0, 0.1, 0.2, 0.3]]), locations={"a": (0, 0), "b": (3, 0)})
>>> _ = build_fields(t, ["b"], [VehicleProfile()])
>>> answer(t, "a", "b", options=PlanOptions(algorithm="exact")).method
'field'
>>> r = answer(t, "a", "b", options=PlanOptions(algorithm="improved"))
>>> r.method, r.gap_pct
('search', 0.0)
>>> answer(t, (1, 0), (2, 0), options=PlanOptions(algorithm="exact")).method
'landmarks'
"""

from __future__ import annotations

import time
from dataclasses import replace

import networkx as nx

from planner.drivable import drivable_path, polyline_metrics
from planner.errors import GoalBlocked, StartBlocked
from planner.fields import FieldSet, fields_of, route_from_field
from planner.landmarks import plan_with_landmarks
from planner.motion import route_drive_s
from planner.road_graph import plan_on_roads, road_graph
from planner.search import PlanOptions, PlanResult, Point, plan, resolve_point
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = ["answer", "drive", "road_graph_of"]


def answer(terrain: Terrain, start: Point, goal: Point, profile: VehicleProfile | None = None,
           options: PlanOptions | None = None, *, fields: FieldSet | None = None) -> PlanResult:
    """Plan ``start`` to ``goal`` using ``fields`` (default: the terrain's own) where they serve.

    Raises what :func:`planner.plan` raises. ``fields`` of another terrain
    version than ``terrain``'s are refused with ``ValueError``.
    """
    profile = profile or VehicleProfile()
    options = options or PlanOptions()
    if options.mode == "roads" and terrain.roads is not None and terrain.roads.roads:
        result = plan_on_roads(terrain, road_graph_of(terrain, profile), start, goal, profile,
                               options=options)
    else:
        result = _grid_answer(terrain, start, goal, profile, options, fields)
    if options.drivable:
        result = drive(terrain, result, profile)
    return replace(result, drive_eta_s=route_drive_s(result.points, profile,
                                                     result.speed_limits))


def drive(terrain: Terrain, result: PlanResult, profile: VehicleProfile) -> PlanResult:
    """``result`` with its grid path turned into the polyline a truck steers.

    The points become :func:`planner.drivable.drivable_path`'s polyline, and
    length, cost, ETA and grade are measured on it (the same physics as the
    simulation's); ``search_cost`` keeps the grid path's cost, so ``gap_pct``
    still says what the search lost against the grid optimum. ``plan_ms``
    includes the post-processing.
    """
    t0 = time.perf_counter()
    d = drivable_path(terrain, result.path, profile)
    length, cost, eta, grade = polyline_metrics(d.points, d.speed_cap_mps, profile)
    limits = d.speed_cap_mps if terrain.speed_cap is not None else None
    return replace(result, points=d.points, length_m=length, cost=cost, eta_s=eta,
                   max_grade_pct=grade, drivable=True, search_cost=result.cost,
                   speed_limits=limits, min_turn_radius_m=d.min_turn_radius_m,
                   tight_turns=d.tight_turns,
                   plan_ms=result.plan_ms + (time.perf_counter() - t0) * 1e3)


def road_graph_of(terrain: Terrain, profile: VehicleProfile) -> nx.DiGraph:
    """The road graph of ``terrain``'s road layer with ``profile``'s travel times, kept with it."""
    assert terrain.roads is not None
    key = ("road_graph", profile)
    graph = terrain._derived.get(key)
    if graph is None:
        graph = terrain._derived[key] = road_graph(terrain, terrain.roads, [profile])
    return graph


def _grid_answer(terrain: Terrain, start: Point, goal: Point, profile: VehicleProfile,
                 options: PlanOptions, fields: FieldSet | None) -> PlanResult:
    fields = fields_of(terrain) if fields is None else fields
    if fields.terrain_version != terrain.version:
        raise ValueError(f"fields of terrain {fields.terrain_version} used on terrain "
                         f"{terrain.version}")
    if not len(fields):
        return plan(terrain, start, goal, profile, options)
    s = resolve_point(terrain, start, field="start")
    g = resolve_point(terrain, goal, field="goal")
    conn = options.connectivity
    at_goal = fields.get(g, profile, conn)
    at_start = fields.get(s, profile, conn)
    if options.algorithm == "exact" and (at_goal is not None or at_start is not None):
        if terrain.blocked[s[1], s[0]]:
            raise StartBlocked(f"start cell {s} is blocked", field="start")
        if terrain.blocked[g[1], g[0]]:
            raise GoalBlocked(f"goal cell {g} is blocked", field="goal")
        if at_goal is not None:
            return route_from_field(at_goal, terrain, s, profile)
        assert at_start is not None
        return route_from_field(at_start, terrain, g, profile, reverse=True)
    if options.algorithm == "exact":
        landmarks = fields.serving(profile, conn)
        if landmarks:
            return plan_with_landmarks(terrain, s, g, landmarks, profile, connectivity=conn,
                                       max_expansions=options.max_expansions,
                                       max_time_s=options.max_time_s)
    result = plan(terrain, s, g, profile, options)
    if at_goal is not None:
        return replace(result, optimal_cost=at_goal.cost_from(terrain, s))
    if at_start is not None:
        return replace(result, optimal_cost=at_start.cost_from(terrain, g))
    return result
