"""Landmark A* (ALT) over distance fields: exact routes between any two cells, fewer expansions.

A :class:`~planner.fields.DistanceField` holds the exact cost ``d_L`` from its
source ``L`` to every cell. The cost and move graph are symmetric, so for any
cells ``v`` and ``t`` the triangle inequality gives ``d(v, t) >= |d_L(t) -
d_L(v)|``: a lower bound on the cost of every route, not only of routes to or
from ``L``. :func:`plan_with_landmarks` runs A* whose heuristic is the largest
of these bounds over a few *active* landmarks and the ``exact`` algorithm's
elevation bound. Each bound is consistent, so their maximum is, and the route
is the proven optimum (the same cost as ``plan(..., PlanOptions(algorithm=
"exact"))``, possibly other cells among equally cheap routes), found with no
more expansions than the elevation bound alone needs, up to ties.

On a terrain with speed caps the bounds stay valid: the fields hold the
capped costs of the very profile searched (a capped field serves one level
speed only, :meth:`~planner.fields.DistanceField.serves`, so loaded and empty
trucks need their own), and the elevation bound is below any capped cost.

Landmarks serve best *behind* an endpoint (the endpoint lies on or near an
optimal route from the landmark to the other endpoint). The site's named
places are natural landmarks (their fields are kept for routes to and from
them anyway); :func:`pick_landmarks` / :func:`build_landmarks` add a few at the
edges of the reachable area by farthest-point selection.

Memory: 8 bytes a cell (float64) of the padded grid ``(rows + 2) x (cols + 2)``
per field, about 32 MB per landmark at 2000 x 2000; a search adds 8 bytes a
cell for its cached heuristic on top of what ``exact`` allocates.

>>> import numpy as np
>>> from planner.fields import build_field
>>> from planner.search import PlanOptions, plan
>>> t = Terrain(np.zeros((5, 9)), locations={"a": (0, 0), "b": (8, 4)})
>>> r = plan_with_landmarks(t, (1, 3), (7, 1), [build_field(t, "a"), build_field(t, "b")])
>>> exact = plan(t, (1, 3), (7, 1), options=PlanOptions(algorithm="exact"))
>>> abs(r.cost - exact.cost) < 1e-9, r.optimal, r.method, r.nodes_expanded <= exact.nodes_expanded
(True, True, 'landmarks', True)
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from planner import kernels, landmark_kernels
from planner.errors import (
    GoalBlocked,
    InvalidOptions,
    StartBlocked,
    Unreachable,
)
from planner.fields import DistanceField, build_field
from planner.graph import MoveGraph, move_graph
from planner.search import (
    PlanOptions,
    PlanResult,
    Point,
    check_status,
    path_metrics,
    resolve_point,
    route_arrays,
    step_limits,
)
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = ["build_landmarks", "landmark_heuristic", "pick_landmarks", "plan_with_landmarks"]

_NO_LIMIT = np.iinfo(np.int64).max


def _check_fields(fields: Sequence[DistanceField], terrain: Terrain, profile: VehicleProfile,
                  connectivity: int, graph: MoveGraph) -> None:
    for f in fields:
        if f.terrain_version != terrain.version:
            raise InvalidOptions(f"the field of {f.source} was built on terrain "
                                 f"{f.terrain_version}, not {terrain.version}", field="fields")
        if (f.profile.grade_limit != profile.grade_limit
                or f.profile.rolling_resistance != profile.rolling_resistance):
            raise InvalidOptions(
                f"the field of {f.source} was built for grade limit "
                f"{f.profile.grade_limit * 100:g} % and rolling resistance "
                f"{f.profile.rolling_resistance:g}, not {profile.grade_limit * 100:g} % and "
                f"{profile.rolling_resistance:g}", field="fields")
        if not f.serves(profile, f.connectivity):  # only a capped field's level speed is left
            raise InvalidOptions(
                f"the field of {f.source} was built on a terrain with speed caps for level "
                f"speed {f.profile.v0_mps:g} m/s, not {profile.v0_mps:g} m/s ({profile.name})",
                field="fields")
        if f.connectivity != connectivity:
            raise InvalidOptions(f"the field of {f.source} was built with {f.connectivity} "
                                 f"moves, not {connectivity}", field="fields")
        if f.cost.shape != graph.z.shape:  # pragma: no cover - a version pins the shape
            raise InvalidOptions(f"the field of {f.source} does not fit this grid",
                                 field="fields")


def _active(fields: Sequence[DistanceField], s: int, g: int,
            active: int) -> tuple[tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """The ``active`` fields with the largest bound ``|d_L(g) - d_L(s)|``, as the kernel wants."""
    scored = []
    for i, f in enumerate(fields):
        dg, ds = float(f.cost[g]), float(f.cost[s])
        if math.isfinite(dg) and math.isfinite(ds):
            scored.append((abs(dg - ds), i))
    scored.sort(key=lambda p: (-p[0], p[1]))
    chosen = [fields[i] for _, i in scored[:active]]
    lm = tuple(f.cost for f in chosen)
    lm_goal = np.array([f.cost[g] for f in chosen], dtype=np.float64)
    return lm, lm_goal


def _lm_args(lm: tuple[NDArray[np.float64], ...],
             lm_goal: NDArray[np.float64]) -> tuple[object, NDArray[np.float64]]:
    # an empty tuple has no element type for numba; an empty 2-D array does the same job
    return (lm if lm else np.empty((0, 1), dtype=np.float64)), lm_goal


def plan_with_landmarks(terrain: Terrain, start: Point, goal: Point,
                        fields: Sequence[DistanceField], profile: VehicleProfile | None = None,
                        *, connectivity: int = 8, max_expansions: int | None = None,
                        max_time_s: float | None = None, active: int = 4) -> PlanResult:
    """The optimal route from ``start`` to ``goal``, by A* with ``fields`` as landmarks.

    The heuristic at a cell ``v`` is the largest of the ``exact`` algorithm's
    elevation bound and ``|d_L(goal) - d_L(v)|`` over the ``active`` fields
    whose bound at the start, ``|d_L(goal) - d_L(start)|``, is largest (fields
    that cannot reach the endpoints are skipped). It is consistent, so the
    cost is the proven optimum: equal to ``plan(..., PlanOptions(algorithm=
    "exact"))``'s; among equally cheap routes the cells may differ. With no
    usable field the search is ``exact``'s own.

    Parameters
    ----------
    terrain, start, goal, profile
        As for :func:`planner.plan` (default profile ``VehicleProfile()``).
    fields
        Distance fields of this terrain version, of ``profile``'s grade limit
        and rolling resistance (on a terrain with speed caps also its level
        speed: :meth:`~planner.fields.DistanceField.serves`), built with
        ``connectivity`` moves (e.g. those of
        the site's named places plus :func:`build_landmarks`). Each holds 8 bytes
        a cell of the padded grid; the search reads them in place, no copy.
    connectivity
        8 (default) or 4 moves.
    max_expansions, max_time_s
        Search budget, as in :class:`planner.PlanOptions`.
    active
        How many landmarks the heuristic uses (at least 1); each costs a read
        per newly reached cell.

    Returns
    -------
    PlanResult
        ``algorithm="exact"``, ``optimal=True``, ``heuristic="landmarks"``,
        ``method="landmarks"``, ``optimal_cost`` the cost.

    Raises
    ------
    InvalidOptions
        A field of another terrain version, grade limit, rolling resistance,
        capped level speed or connectivity; ``active`` or a budget out of range.
    UnknownLocation, OutOfBounds, StartBlocked, GoalBlocked, Unreachable, BudgetExceeded
        As :func:`planner.plan` raises them.
    """
    t0 = time.perf_counter()
    profile = profile or VehicleProfile()
    options = PlanOptions(algorithm="exact", connectivity=connectivity,  # type: ignore[arg-type]
                          max_expansions=max_expansions, max_time_s=max_time_s)
    if isinstance(active, bool) or not isinstance(active, int) or active < 1:
        raise InvalidOptions(f"active must be a positive integer, got {active!r}",
                             field="active")
    s_cell = resolve_point(terrain, start, field="start")
    g_cell = resolve_point(terrain, goal, field="goal")
    if terrain.blocked[s_cell[1], s_cell[0]]:
        raise StartBlocked(f"start cell {s_cell} is blocked", field="start")
    if terrain.blocked[g_cell[1], g_cell[0]]:
        raise GoalBlocked(f"goal cell {g_cell} is blocked", field="goal")
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    _check_fields(fields, terrain, profile, connectivity, graph)
    s = graph.index(*s_cell)
    g = graph.index(*g_cell)
    if graph.component[s] != graph.component[g]:
        raise Unreachable(
            f"no route from {s_cell} to {g_cell} with {connectivity} moves, grades up "
            f"to {profile.grade_limit * 100:g} % and the current obstacles", field="goal")
    if s == g:
        status, cost, expanded, path = kernels.FOUND, 0.0, 0, np.array([s], dtype=np.int64)
    else:
        lm, lm_goal = _lm_args(*_active(fields, s, g, active))
        status, cost, expanded, path = landmark_kernels.landmark_astar_kernel(
            graph.z, graph.moves, graph.offsets, graph.step_xy, graph.width, graph.cell_x,
            graph.cell_y, s, g, 1.0 / profile.rolling_resistance, graph.inv_cap,
            profile.v0_mps, 1.0 / graph.grade_limit, graph.connectivity == 8, lm, lm_goal, 0.0,
            options.max_expansions or _NO_LIMIT, options.max_time_s or 0.0)
    check_status(status, expanded, s_cell, g_cell, max_expansions, max_time_s)
    cells, world = route_arrays(terrain, graph, path)
    length, _, eta, max_grade = path_metrics(terrain, cells, profile)
    return PlanResult(
        path=cells, points=world,
        length_m=length, cost=float(cost), eta_s=eta, max_grade_pct=max_grade,
        nodes_expanded=int(expanded), plan_ms=(time.perf_counter() - t0) * 1e3,
        algorithm="exact", optimal=True, alpha=0.0, heuristic="landmarks",
        terrain_version=terrain.version, profile=profile.name, method="landmarks",
        optimal_cost=float(cost), speed_limits=step_limits(terrain, cells))


def landmark_heuristic(terrain: Terrain, goal: Point, fields: Sequence[DistanceField],
                       profile: VehicleProfile | None = None, *, connectivity: int = 8,
                       start: Point | None = None, active: int | None = None
                       ) -> NDArray[np.float64]:
    """The heuristic :func:`plan_with_landmarks` uses towards ``goal``, at every cell.

    A ``(rows, cols)`` array (``inf`` where a landmark cannot reach the cell).
    With ``start`` and ``active``, over the active set that query would pick;
    else over every field that reaches ``goal``. For tests and diagnostics.
    """
    profile = profile or VehicleProfile()
    g_cell = resolve_point(terrain, goal, field="goal")
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    _check_fields(fields, terrain, profile, connectivity, graph)
    g = graph.index(*g_cell)
    s = g if start is None else graph.index(*resolve_point(terrain, start, field="start"))
    k = len(fields) if active is None else active
    if start is None:
        usable = [f for f in fields if math.isfinite(f.cost[g])]
        lm = tuple(f.cost for f in usable)
        lm_goal = np.array([f.cost[g] for f in usable], dtype=np.float64)
    else:
        lm, lm_goal = _active(fields, s, g, k)
    h = landmark_kernels.heuristic_kernel(
        graph.z, graph.width, graph.cell_x, graph.cell_y, g, 1.0 / profile.rolling_resistance,
        1.0 / graph.grade_limit, graph.connectivity == 8, *_lm_args(lm, lm_goal))
    return np.asarray(h).reshape(graph.rows + 2, graph.cols + 2)[1:-1, 1:-1].copy()


def _corner_most(terrain: Terrain, graph: MoveGraph) -> Cell:
    """The free cell of the largest component nearest a grid corner."""
    comp = graph.component.reshape(graph.rows + 2, graph.cols + 2)[1:-1, 1:-1]
    labels, counts = np.unique(comp[comp >= 0], return_counts=True)
    if labels.size == 0:
        raise StartBlocked("every cell of the terrain is blocked", field="seed_points")
    rows, cols = np.nonzero(comp == labels[np.argmax(counts)])
    best: tuple[float, Cell] | None = None
    for cr, cc in ((0, 0), (0, graph.cols - 1), (graph.rows - 1, 0),
                   (graph.rows - 1, graph.cols - 1)):
        d = np.hypot((rows - cr) * terrain.cell_y, (cols - cc) * terrain.cell_x)
        i = int(np.argmin(d))
        if best is None or d[i] < best[0]:
            best = (float(d[i]), (int(cols[i]), int(rows[i])))
    assert best is not None
    return best[1]


def build_landmarks(terrain: Terrain, profile: VehicleProfile | None, count: int, *,
                    connectivity: int = 8, seed_points: Sequence[Point] = (),
                    seed_fields: Sequence[DistanceField] = (),
                    by: Literal["plane", "cost"] = "plane") -> list[DistanceField]:
    """``count`` new landmark fields, chosen by farthest-point selection.

    The seeds are ``seed_fields`` (kept, not rebuilt; e.g. the fields of the
    site's named places) plus the fields of ``seed_points``; with neither, the
    free cell of the largest component nearest a grid corner is the first
    landmark. Each next landmark is the cell of the largest component (or,
    ``by="cost"``, of those the chosen fields reach) farthest from every
    landmark chosen so far: by horizontal distance (``by="plane"``, the
    default: the picks spread to the corners and edges of the map, which is
    what a landmark needs to lie *behind* many endpoints) or by field cost
    (``by="cost"``, the classic rule for road networks; on a pit it piles the
    picks into the bench pocket dearest to reach, which helped no query in
    measurements). Each pick's field is built and returned.

    Returns the new fields only: those of ``seed_points`` first, then the
    ``count`` picked ones (the corner start counts as one; fewer if every
    reachable cell is a landmark), each 8 bytes a cell of the padded grid
    (32 MB at 2000 x 2000; about 1.5 s to build each there).

    Raises
    ------
    InvalidOptions
        ``count`` negative, ``by`` unknown, or a seed field of another terrain,
        profile or connectivity.
    UnknownLocation, OutOfBounds, StartBlocked
        For a seed point, as :func:`planner.fields.build_field` raises them.
    """
    profile = profile or VehicleProfile()
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise InvalidOptions(f"count must be a non-negative integer, got {count!r}",
                             field="count")
    if by not in ("plane", "cost"):
        raise InvalidOptions(f"by must be 'plane' or 'cost', got {by!r}", field="by")
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    _check_fields(seed_fields, terrain, profile, connectivity, graph)
    new = [build_field(terrain, p, profile, connectivity=connectivity) for p in seed_points]
    chosen = [*seed_fields, *new]
    if not chosen:
        if count == 0:
            return []
        new.append(build_field(terrain, _corner_most(terrain, graph), profile,
                               connectivity=connectivity))
        chosen.append(new[-1])
        count -= 1
    if by == "plane":
        picks = _plane_picks(terrain, graph, [f.source for f in chosen], count)
        return [*new, *(build_field(terrain, c, profile, connectivity=connectivity)
                        for c in picks)]
    nearest = np.minimum.reduce([f.cost for f in chosen])
    for _ in range(count):
        far = np.where(np.isfinite(nearest), nearest, -1.0)
        i = int(np.argmax(far))
        if far[i] <= 0.0:
            break  # every reachable cell is a landmark already
        f = build_field(terrain, graph.cell(i), profile, connectivity=connectivity)
        new.append(f)
        np.minimum(nearest, f.cost, out=nearest)
    return new


def pick_landmarks(terrain: Terrain, profile: VehicleProfile | None, count: int, *,
                   connectivity: int = 8, seed_points: Sequence[Point] = (),
                   by: Literal["plane", "cost"] = "plane") -> list[Cell]:
    """The cells of ``count`` landmarks picked as :func:`build_landmarks` picks them (seeds
    excluded).

    By horizontal distance (``by="plane"``) no field is built: the picks
    depend on the seeds' positions only (with no seed, the corner-most free
    cell is the first pick). By cost, picking builds the fields; call
    :func:`build_landmarks` to keep them.
    """
    if by != "plane":
        fields = build_landmarks(terrain, profile, count, connectivity=connectivity,
                                 seed_points=seed_points, by=by)
        return [f.source for f in fields[len(seed_points):]]
    profile = profile or VehicleProfile()
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise InvalidOptions(f"count must be a non-negative integer, got {count!r}",
                             field="count")
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    seeds = [resolve_point(terrain, p, field="seed_points") for p in seed_points]
    if not seeds and count:
        seeds = [_corner_most(terrain, graph)]
        return [seeds[0], *_plane_picks(terrain, graph, seeds, count - 1)]
    return _plane_picks(terrain, graph, seeds, count)


def _plane_picks(terrain: Terrain, graph: MoveGraph, seeds: Sequence[Cell],
                 count: int) -> list[Cell]:
    """Farthest-point selection by horizontal distance over the largest component."""
    comp = graph.component
    main = np.bincount(comp[comp >= 0]).argmax()
    col = (np.arange(comp.size) % graph.width - 1) * terrain.cell_x
    row = (np.arange(comp.size) // graph.width - 1) * terrain.cell_y
    nearest = np.where(comp == main, np.inf, -1.0)
    picks: list[Cell] = []

    def near(i: int) -> None:
        np.minimum(nearest, np.hypot(col - col[i], row - row[i]), out=nearest)
        nearest[i] = -1.0

    for cell in seeds:
        near(graph.index(*cell))
    for _ in range(count):
        i = int(np.argmax(nearest))
        if nearest[i] <= 0.0:
            break  # every reachable cell is a landmark already
        picks.append(graph.cell(i))
        near(i)
    return picks
