"""``plan()``: one function in front of every search algorithm.

Algorithms (``PlanOptions.algorithm``):

``astar``
    Unidirectional A*, the paper's baseline (its ref. [3]). Heuristic eq. 7
    with ``alpha`` (default 0: the 3-D Euclidean distance, consistent, so the
    result is optimal).
``bidirectional``
    Traditional bidirectional A* (the paper's ref. [20]): forward and backward
    searches in lock step, each aiming at the far endpoint, stopping at the
    first node closed by both sides. Not optimal.
``improved``
    The paper's improved bidirectional A* (the default): the slope cost of
    eq. 6, the heuristic of eq. 7 with dynamic alpha by default (1 near an
    obstacle, else 0), virtual target points (each side aims at the node the
    other side expanded last), synchronous expansion, stop at the first node
    closed by both sides. Not optimal.
``exact``
    A* with the admissible, consistent elevation-aware heuristic
    ``max(d_xy, |dz| / i_max) + |dz| / f``: the proven optimum, and usually the
    fewest expansions of any exact search here (``../shared/PERF.md``: optimal
    bidirectional rules such as NBA* expanded 1.3-4.4x more on pit terrain).

``PlanResult.optimal`` is true only when the algorithm and heuristic prove the
optimum: ``exact``, or ``astar`` with a fixed ``alpha = 0`` (either heuristic).

On a terrain with speed caps (``Terrain.speed_cap``) every search minimises
the capped cost ``O * max(1 + |i| / f, v0 / cap_move)`` (:mod:`planner.kernels`),
still ``v0`` times the travel time; the heuristics stay admissible (caps only
raise costs), so the optimality claims above hold, at the price of more
expansions where caps make routes much slower than the slope alone.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import TYPE_CHECKING, Literal, cast

import numpy as np
from numpy.typing import NDArray

from planner import kernels
from planner.errors import (
    BudgetExceeded,
    GoalBlocked,
    InvalidOptions,
    StartBlocked,
    Unreachable,
)
from planner.graph import MoveGraph, move_graph
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

if TYPE_CHECKING:
    from planner.drivable import TightTurn

__all__ = ["ALGORITHMS", "HEURISTICS", "MODES", "PlanOptions", "PlanResult", "Point",
           "path_metrics", "plan", "route_arrays", "step_limits"]

Algorithm = Literal["astar", "bidirectional", "improved", "exact"]
ALGORITHMS: tuple[str, ...] = ("astar", "bidirectional", "improved", "exact")
HEURISTICS: tuple[str, ...] = ("eq7", "elevation")
BALANCES: tuple[str, ...] = ("alternate", "smaller_open")
MODES: tuple[str, ...] = ("grid", "roads")
Point = Cell | str
"""A cell ``(col, row)`` or the name of a terrain location."""

_NO_LIMIT = np.iinfo(np.int64).max


@dataclass(frozen=True)
class PlanOptions:
    """Per-call planner options.

    Parameters
    ----------
    algorithm
        One of :data:`ALGORITHMS`.
    alpha
        Weight of eq. 7 in [0, 1], ``"dynamic"``, or ``None`` for the
        algorithm's default (``improved``: dynamic; ``astar`` and
        ``bidirectional``: 0). Ignored by ``heuristic="elevation"``; ``exact``
        refuses any alpha but ``None`` or 0.
    heuristic
        ``"eq7"`` (the paper's) or ``"elevation"`` (admissible, consistent);
        ``exact`` always uses ``"elevation"``.
    connectivity
        8 (default) or 4 moves.
    balance
        Two-sided searches only: ``"alternate"`` (the paper's synchronous
        expansion, one node a side in turn) or ``"smaller_open"`` (expand the
        side whose open list is smaller).
    max_expansions, max_time_s
        Search budget; past it :class:`~planner.errors.BudgetExceeded`. The
        clock is read every 4096 expansions.
    mode
        ``"grid"`` (a search over the cells) or ``"roads"`` (the road graph's
        fastest way between road nodes, the legs to it searched:
        :mod:`planner.road_graph`; a terrain without roads plans ``grid``).
        Read by :func:`planner.answer.answer`; :func:`plan` always searches the grid.
    drivable
        Turn the grid path into the polyline a truck steers
        (:func:`planner.drivable.drive`). Read by :func:`planner.answer.answer`;
        :func:`plan` returns the grid path.
    """

    algorithm: Algorithm = "improved"
    alpha: float | Literal["dynamic"] | None = None
    heuristic: Literal["eq7", "elevation"] = "eq7"
    connectivity: Literal[4, 8] = 8
    balance: Literal["alternate", "smaller_open"] = "alternate"
    max_expansions: int | None = None
    max_time_s: float | None = None
    mode: Literal["grid", "roads"] = "grid"
    drivable: bool = False

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise InvalidOptions(f"unknown algorithm {self.algorithm!r}; choose one of "
                                 f"{', '.join(ALGORITHMS)}", field="algorithm")
        if self.heuristic not in HEURISTICS:
            raise InvalidOptions(f"unknown heuristic {self.heuristic!r}; choose one of "
                                 f"{', '.join(HEURISTICS)}", field="heuristic")
        a = self.alpha
        if a is not None and a != "dynamic" and (
                isinstance(a, bool) or not isinstance(a, int | float) or not 0.0 <= a <= 1.0):
            raise InvalidOptions(f"alpha must be a number in [0, 1] or 'dynamic', got {a!r}",
                                 field="alpha")
        if self.algorithm == "exact" and a not in (None, 0, 0.0):
            raise InvalidOptions("the exact algorithm uses an admissible heuristic; alpha must be"
                                 " unset or 0", field="alpha")
        if self.connectivity not in (4, 8):
            raise InvalidOptions(f"connectivity must be 4 or 8, got {self.connectivity!r}",
                                 field="connectivity")
        if self.mode not in MODES:
            raise InvalidOptions(f"unknown mode {self.mode!r}; choose one of "
                                 f"{', '.join(MODES)}", field="mode")
        if self.balance not in BALANCES:
            raise InvalidOptions(f"unknown balance {self.balance!r}; choose one of "
                                 f"{', '.join(BALANCES)}", field="balance")
        if self.max_expansions is not None and (
                isinstance(self.max_expansions, bool) or not isinstance(self.max_expansions, int)
                or self.max_expansions < 1):
            raise InvalidOptions(f"max_expansions must be a positive integer, got "
                                 f"{self.max_expansions!r}", field="max_expansions")
        if self.max_time_s is not None and not (
                isinstance(self.max_time_s, int | float) and self.max_time_s > 0
                and math.isfinite(self.max_time_s)):
            raise InvalidOptions(f"max_time_s must be a positive number, got {self.max_time_s!r}",
                                 field="max_time_s")

    @property
    def effective_heuristic(self) -> str:
        return "elevation" if self.algorithm == "exact" else self.heuristic

    @property
    def effective_alpha(self) -> float | Literal["dynamic"]:
        """The alpha actually used (0 under the elevation heuristic)."""
        if self.effective_heuristic == "elevation":
            return 0.0
        if self.alpha is None:
            return "dynamic" if self.algorithm == "improved" else 0.0
        return self.alpha if self.alpha == "dynamic" else float(self.alpha)

    @property
    def proves_optimum(self) -> bool:
        return self.algorithm == "exact" or (self.algorithm == "astar"
                                             and self.effective_alpha == 0.0)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned route.

    ``path`` holds the route's cells from start to goal inclusive as ``(col, row)``
    rows of a read-only ``(n, 2)`` int64 array, ``points`` their world
    ``(x, y, z)`` centres (``(n, 3)`` float64); :attr:`cells` and
    :attr:`waypoints` are the same as tuples, made on first use (about 0.3 µs a
    cell: a caller that needs speed reads the arrays). ``cost`` is eq. 6
    summed (metres weighted by the slope factor, or on a capped terrain by the
    larger of it and ``v0 / cap``; so ``cost = v0 * eta_s`` either way),
    ``length_m`` the 3-D length, ``eta_s`` the travel time of the profile,
    ``max_grade_pct`` the steepest |slope| on the route.
    ``optimal`` is true only when the search proves the cost minimal.
    ``method`` says how it was answered: ``"search"`` (a search from start to
    goal), ``"field"`` (read out of a distance field, :mod:`planner.fields`)
    or ``"landmarks"`` (A* with distance fields as landmarks).
    ``optimal_cost`` is the proven optimum of the same query where one is
    known (a field covers an endpoint), else None; :attr:`gap_pct` compares.

    A ``drivable`` result (:func:`planner.drivable.drive`) keeps the grid
    ``path`` the search found, while ``points`` is the polyline a truck steers
    and ``length_m``, ``cost``, ``eta_s``, ``max_grade_pct`` are the polyline's;
    ``search_cost`` is then the grid path's cost (what :attr:`gap_pct` compares
    with the grid optimum), ``speed_limits`` the limit of each step between
    points (m/s, ``inf``: none; None: no limits at all), ``min_turn_radius_m``
    its tightest turn and ``tight_turns`` each turn tighter than the truck's
    turning radius.

    ``eta_s`` is the cruise time (every step at its slope speed, no acceleration
    or braking: what the search minimises); ``drive_eta_s``, set by
    :func:`planner.answer`, is the time from standstill to standstill with the
    profile's acceleration and braking on ``points``
    (:func:`planner.motion.route_drive_s`), None on a raw search result.
    :attr:`planned_eta_s` is the one a dispatcher publishes.
    """

    path: NDArray[np.int64] = field(repr=False)
    points: NDArray[np.float64] = field(repr=False)
    length_m: float
    cost: float
    eta_s: float
    max_grade_pct: float
    nodes_expanded: int
    plan_ms: float
    algorithm: str
    optimal: bool
    alpha: float | str
    heuristic: str
    terrain_version: str
    profile: str = field(default="loaded")
    method: str = "search"
    optimal_cost: float | None = None
    drivable: bool = False
    search_cost: float | None = None
    speed_limits: NDArray[np.float64] | None = field(default=None, repr=False)
    min_turn_radius_m: float | None = None
    tight_turns: tuple[TightTurn, ...] = ()
    drive_eta_s: float | None = None

    def __eq__(self, other: object) -> bool:
        """Equal values (the arrays compared element by element), like a dataclass's ``==``."""
        if not isinstance(other, PlanResult):
            return NotImplemented
        return all(np.array_equal(a, np.asarray(b)) if isinstance(a, np.ndarray) else a == b
                   for a, b in zip(self._values(), other._values(), strict=True))

    __hash__ = None  # type: ignore[assignment]  # mutable-looking arrays: not hashable

    def _values(self) -> list[object]:
        return [getattr(self, f.name) for f in fields(self)]

    @cached_property
    def cells(self) -> tuple[Cell, ...]:
        """The route's cells ``(col, row)`` from start to goal."""
        return tuple(map(tuple, self.path.tolist()))

    @cached_property
    def waypoints(self) -> tuple[tuple[float, float, float], ...]:
        """The world ``(x, y, z)`` centres of :attr:`cells`."""
        return tuple(map(tuple, self.points.tolist()))

    @property
    def planned_eta_s(self) -> float:
        """The planned ETA: ``drive_eta_s`` where known, else the cruise ``eta_s``."""
        return self.eta_s if self.drive_eta_s is None else self.drive_eta_s

    @property
    def cruise_eta_s(self) -> float:
        """The cruise ETA (``eta_s``: no acceleration or braking)."""
        return self.eta_s

    @property
    def gap_pct(self) -> float | None:
        """How much dearer than the optimum this route is, in % (None: optimum unknown).

        Never negative: a route cheaper than the optimum by rounding counts as 0.
        """
        if self.optimal_cost is None:
            return None
        if self.optimal_cost <= 0.0:
            return 0.0
        cost = self.cost if self.search_cost is None else self.search_cost
        return max(0.0, (cost - self.optimal_cost) / self.optimal_cost * 100.0)

    def as_dict(self) -> dict[str, object]:
        return {"cells": self.path.tolist(), "waypoints": self.points.tolist(),
                "length_m": self.length_m,
                "cost": self.cost, "eta_s": self.eta_s, "max_grade_pct": self.max_grade_pct,
                "nodes_expanded": self.nodes_expanded, "plan_ms": self.plan_ms,
                "algorithm": self.algorithm, "optimal": self.optimal, "alpha": self.alpha,
                "heuristic": self.heuristic, "terrain_version": self.terrain_version,
                "profile": self.profile, "method": self.method,
                "optimal_cost": self.optimal_cost, "gap_pct": self.gap_pct,
                "drivable": self.drivable, "search_cost": self.search_cost,
                "speed_limits_mps": self.speed_limits_mps,
                "min_turn_radius_m": self.min_turn_radius_m,
                "tight_turns": [{"x": t.x, "y": t.y, "radius_m": t.radius_m}
                                for t in self.tight_turns],
                "drive_eta_s": self.drive_eta_s}

    @property
    def speed_limits_mps(self) -> tuple[float | None, ...] | None:
        """:attr:`speed_limits` as the wire has them: None for a step without a limit."""
        if self.speed_limits is None:
            return None
        return tuple(v if v != math.inf else None for v in self.speed_limits.tolist())


def resolve_point(terrain: Terrain, point: Point, *, field: str) -> Cell:
    """A cell from a location name or a ``(col, row)`` pair, checked against the grid."""
    if isinstance(point, str):
        return terrain.cell_of_location(point, field=field)
    return terrain.check_cell(point, field=field)


def route_arrays(terrain: Terrain, graph: MoveGraph,
                 path: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The read-only ``(col, row)`` cells and world ``(x, y, z)`` points of padded indices."""
    cells = graph.cells(path)
    world = np.column_stack([terrain.origin[0] + cells[:, 0] * terrain.cell_x,
                             terrain.origin[1] + cells[:, 1] * terrain.cell_y,
                             terrain.z[cells[:, 1], cells[:, 0]]])
    cells.setflags(write=False)
    world.setflags(write=False)
    return cells, world


def step_limits(terrain: Terrain, cells: NDArray[np.int64]) -> NDArray[np.float64] | None:
    """The speed limit of each step of a route of ``(col, row)`` rows: the lower of its two
    cells' caps (m/s, ``inf``: none), read-only; None on a terrain without caps."""
    if terrain.speed_cap is None:
        return None
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    at = terrain.speed_cap[cells[:, 1], cells[:, 0]].astype(np.float64)
    out = np.minimum(at[:-1], at[1:])
    out.setflags(write=False)
    return out


def path_metrics(terrain: Terrain, cells: NDArray[np.int64],
                 profile: VehicleProfile) -> tuple[float, float, float, float]:
    """``(length_m, cost, eta_s, max_grade_pct)`` of a route given as ``(col, row)`` rows.

    Computed from the cells alone with the vehicle model, independently of
    the search: eq. 6 for the cost, the sum of step length / v_i for the ETA.
    On a terrain with speed caps a step's cap is the lower of its two cells',
    its speed ``profile.speed_mps(grade, cap)`` and its cost
    ``O * max(1 + |i| / f, v0 * (1 / cap))`` (the kernels' floor, same rounding),
    so ``cost == v0 * eta_s`` up to rounding, as without caps.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if len(cells) < 2:
        return 0.0, 0.0, 0.0, 0.0
    z = terrain.z[cells[:, 1], cells[:, 0]]
    dx = np.diff(cells[:, 0]) * terrain.cell_x
    dy = np.diff(cells[:, 1]) * terrain.cell_y
    dz = np.diff(z)
    horiz = np.hypot(dx, dy)
    step = np.sqrt(horiz * horiz + dz * dz)
    grade = dz / horiz
    factor = 1.0 + np.abs(grade) / profile.rolling_resistance
    cap = step_limits(terrain, cells)
    if cap is None:
        eta = float(np.sum(step / profile.speed_mps(grade)))
    else:
        eta = float(np.sum(step / profile.speed_mps(grade, cap)))
        factor = np.maximum(factor, profile.v0_mps * (1.0 / cap))  # inf: no cap, 0
    return float(step.sum()), float(np.sum(step * factor)), eta, float(np.abs(grade).max() * 100)


def plan(terrain: Terrain, start: Point, goal: Point, profile: VehicleProfile | None = None,
         options: PlanOptions | None = None) -> PlanResult:
    """Plan a route from ``start`` to ``goal``.

    Parameters
    ----------
    terrain
        The terrain snapshot.
    start, goal
        Cells ``(col, row)`` or location names.
    profile
        The truck and its load state; default :class:`VehicleProfile()` (loaded).
    options
        :class:`PlanOptions`; default the paper's ``improved`` algorithm.

    Raises
    ------
    UnknownLocation, OutOfBounds, StartBlocked, GoalBlocked
        Checked first, before any search.
    Unreachable
        Start and goal lie in different components of the move graph; refused
        without searching.
    BudgetExceeded
        The search hit ``max_expansions`` or ``max_time_s``.

    Notes
    -----
    The precomputed :class:`~planner.graph.MoveGraph` for the profile's grade
    limit is kept with the terrain, so the first query on a terrain pays for
    it (about 0.3 s at 2000 x 2000) and later ones do not.

    >>> import numpy as np
    >>> t = Terrain(np.array([[0.0, 0.1, 0.2, 0.3]]), locations={"a": (0, 0), "b": (3, 0)})
    >>> r = plan(t, "a", "b", options=PlanOptions(algorithm="exact"))
    >>> r.cells, round(r.length_m, 3), round(r.max_grade_pct, 1), r.optimal
    (((0, 0), (1, 0), (2, 0), (3, 0)), 3.015, 10.0, True)
    """
    t0 = time.perf_counter()
    profile = profile or VehicleProfile()
    options = options or PlanOptions()
    s_cell = resolve_point(terrain, start, field="start")
    g_cell = resolve_point(terrain, goal, field="goal")
    if terrain.blocked[s_cell[1], s_cell[0]]:
        raise StartBlocked(f"start cell {s_cell} is blocked", field="start")
    if terrain.blocked[g_cell[1], g_cell[0]]:
        raise GoalBlocked(f"goal cell {g_cell} is blocked", field="goal")
    graph = move_graph(terrain, profile.grade_limit, options.connectivity)
    s = graph.index(*s_cell)
    g = graph.index(*g_cell)
    if graph.component[s] != graph.component[g]:
        raise Unreachable(
            f"no route from {s_cell} to {g_cell} with {options.connectivity} moves, grades up "
            f"to {profile.grade_limit * 100:g} % and the current obstacles", field="goal")
    status, cost, expanded, path = _run(graph, s, g, profile, options)
    check_status(status, expanded, s_cell, g_cell, options.max_expansions, options.max_time_s)
    cells, world = route_arrays(terrain, graph, path)
    length, _, eta, max_grade = path_metrics(terrain, cells, profile)
    return PlanResult(
        path=cells, points=world, length_m=length,
        cost=float(cost), eta_s=eta, max_grade_pct=max_grade, nodes_expanded=int(expanded),
        plan_ms=(time.perf_counter() - t0) * 1e3, algorithm=options.algorithm,
        optimal=options.proves_optimum, alpha=options.effective_alpha,
        heuristic=options.effective_heuristic, terrain_version=terrain.version,
        profile=profile.name, speed_limits=step_limits(terrain, cells))


def check_status(status: int, expanded: int, s_cell: Cell, g_cell: Cell,
                 max_expansions: int | None, max_time_s: float | None) -> None:
    """Raise what a kernel's ``status`` means when it is not ``FOUND``.

    Raises
    ------
    BudgetExceeded
        The search stopped at ``max_expansions`` or ``max_time_s``.
    Unreachable
        It ran out of nodes (the components check makes this unreachable in practice).
    """
    if status in (kernels.OUT_OF_EXPANSIONS, kernels.OUT_OF_TIME):
        reason = "expansions" if status == kernels.OUT_OF_EXPANSIONS else "time"
        limit = f"{max_expansions} expansions" if reason == "expansions" else f"{max_time_s:g} s"
        raise BudgetExceeded(f"search stopped at its budget of {limit} after {expanded} "
                             f"expansions, before reaching the goal", reason=reason,
                             nodes_expanded=int(expanded))
    if status != kernels.FOUND:  # pragma: no cover - components make this unreachable
        raise Unreachable(f"no route from {s_cell} to {g_cell}", field="goal")


def _run(graph: MoveGraph, s: int, g: int, profile: VehicleProfile,
         options: PlanOptions) -> tuple[int, float, int, NDArray[np.int64]]:
    if s == g:
        return kernels.FOUND, 0.0, 0, np.array([s], dtype=np.int64)
    alpha = options.effective_alpha
    # the heuristic is selected by argument types (see planner.kernels)
    if options.effective_heuristic == "elevation":
        weight, near = None, None
    elif alpha == "dynamic":
        weight, near = None, graph.near_obstacle
    else:
        weight, near = float(cast(float, alpha)), None
    common = (graph.z, graph.moves, graph.offsets, graph.step_xy, graph.width, graph.cell_x,
              graph.cell_y, s, g, 1.0 / profile.rolling_resistance, graph.inv_cap,
              profile.v0_mps, 1.0 / graph.grade_limit, weight, near, graph.connectivity == 8)
    budget = options.max_expansions or _NO_LIMIT
    if options.algorithm in ("astar", "exact"):
        ws = kernels.workspace(graph.z.size, 1)
        out = kernels.astar_kernel(*common, budget, options.max_time_s or 0.0,
                                   *(a[0] for a in ws))
    else:
        out = kernels.bidirectional_kernel(*common, options.algorithm == "improved",
                                           options.balance == "smaller_open", budget,
                                           options.max_time_s or 0.0,
                                           *kernels.workspace(graph.z.size, 2))
    status, cost, expanded, path = out
    return int(status), float(cost), int(expanded), path
