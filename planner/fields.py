"""Distance fields: one exact search from a named place, then any route to or from it read out.

:func:`build_field` runs one compiled single-source search over the whole
move graph of a profile (``planner.kernels.field_kernel``): the exact eq. 6
cost between ``source`` and every cell. The cost of a move is symmetric in
``|dz|`` and the move graph is symmetric, so one field serves routes *to* and
*from* its source. :func:`route_from_field` reads a route out of it by
descending the field, with no search: the optimum (ties broken by move
order, so the cells may differ from another optimal route's, never the cost).

Memory: 8 bytes a cell (float64) of the padded grid, ``(rows + 2) x (cols + 2)``.
A field belongs to one terrain version and one profile's grade limit and
rolling resistance; :func:`route_from_field` refuses another terrain.

Issue 12's first step: fields are built and read here, in the pure planner;
the dispatcher does not use them yet.

>>> import numpy as np
>>> from planner.search import PlanOptions, plan
>>> t = Terrain(np.array([[0.0, 0.1, 0.2, 0.3]]), locations={"a": (0, 0), "b": (3, 0)})
>>> f = build_field(t, "b")
>>> r = route_from_field(f, t, "a")
>>> r.cells == plan(t, "a", "b", options=PlanOptions(algorithm="exact")).cells, r.optimal
(True, True)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner import kernels
from planner.errors import InvalidOptions, StartBlocked, Unreachable
from planner.graph import move_graph
from planner.search import PlanResult, Point, path_metrics, resolve_point
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = ["DistanceField", "build_field", "route_from_field"]


@dataclass(frozen=True, eq=False)
class DistanceField:
    """The exact cost between ``source`` and every cell, for one terrain version and profile.

    ``cost`` is over the padded flat grid of the profile's move graph
    (``inf``: not reachable from ``source``); ``build_ms`` and ``expanded``
    say what building it took.
    """

    source: Cell
    profile: VehicleProfile
    connectivity: int
    terrain_version: str
    cost: NDArray[np.float64] = field(repr=False)
    build_ms: float
    expanded: int

    @property
    def nbytes(self) -> int:
        return int(self.cost.nbytes)

    def cost_from(self, terrain: Terrain, cell: Cell) -> float:
        """The optimal cost between ``cell`` and the source (``inf`` if unreachable)."""
        graph = move_graph(terrain, self.profile.grade_limit, self.connectivity)
        return float(self.cost[graph.index(*cell)])


def build_field(terrain: Terrain, source: Point, profile: VehicleProfile | None = None, *,
                connectivity: int = 8) -> DistanceField:
    """The distance field of ``source`` (a location name or a ``(col, row)`` cell).

    Raises
    ------
    UnknownLocation, OutOfBounds, StartBlocked
        For the source, as :func:`planner.plan` does for a start.
    """
    t0 = time.perf_counter()
    profile = profile or VehicleProfile()
    cell = resolve_point(terrain, source, field="source")
    if terrain.blocked[cell[1], cell[0]]:
        raise StartBlocked(f"source cell {cell} is blocked", field="source")
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    cost, expanded = kernels.field_kernel(
        graph.z, graph.moves, graph.offsets, graph.step_xy, graph.width, graph.cell_x,
        graph.cell_y, graph.index(*cell), 1.0 / profile.rolling_resistance,
        graph.connectivity == 8)
    return DistanceField(cell, profile, connectivity, terrain.version, cost,
                         (time.perf_counter() - t0) * 1e3, int(expanded))


def route_from_field(f: DistanceField, terrain: Terrain, start: Point) -> PlanResult:
    """The optimal route from ``start`` to the field's source, read out of ``f``.

    For the route *from* the source to ``start``, reverse the cells: the cost is
    the same (symmetric), the ETA is not (uphill and downhill speeds differ), so
    compute it with :func:`planner.search.path_metrics` on the reversed cells.

    Raises
    ------
    InvalidOptions
        ``f`` was built on another terrain version.
    UnknownLocation, OutOfBounds, StartBlocked, Unreachable
        For ``start``, as :func:`planner.plan` does.
    """
    t0 = time.perf_counter()
    if f.terrain_version != terrain.version:
        raise InvalidOptions(f"the field of {f.source} was built on terrain "
                             f"{f.terrain_version}, not {terrain.version}", field="field")
    cell = resolve_point(terrain, start, field="start")
    if terrain.blocked[cell[1], cell[0]]:
        raise StartBlocked(f"start cell {cell} is blocked", field="start")
    graph = move_graph(terrain, f.profile.grade_limit, f.connectivity)
    path = kernels.field_path_kernel(graph.z, graph.moves, graph.offsets, graph.step_xy,
                                     1.0 / f.profile.rolling_resistance, f.cost,
                                     graph.index(*cell), graph.index(*f.source))
    if path.size == 0:
        raise Unreachable(f"no route from {cell} to {f.source} with {f.connectivity} moves "
                          f"and grades up to {f.profile.grade_limit * 100:g} %", field="start")
    cells = graph.cells(path)
    length, _, eta, max_grade = path_metrics(terrain, cells, f.profile)
    world = np.column_stack([terrain.origin[0] + cells[:, 0] * terrain.cell_x,
                             terrain.origin[1] + cells[:, 1] * terrain.cell_y,
                             terrain.z[cells[:, 1], cells[:, 0]]])
    return PlanResult(
        cells=tuple(map(tuple, cells.tolist())), waypoints=tuple(map(tuple, world.tolist())),
        length_m=length, cost=float(f.cost[path[0]]), eta_s=eta, max_grade_pct=max_grade,
        nodes_expanded=0, plan_ms=(time.perf_counter() - t0) * 1e3, algorithm="exact",
        optimal=True, alpha=0.0, heuristic="field", terrain_version=terrain.version,
        profile=f.profile.name)
