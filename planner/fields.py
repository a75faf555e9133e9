"""Distance fields: one exact search from a named place, then any route to or from it read out.

:func:`build_field` runs one compiled single-source search over the whole
move graph of a profile (``planner.field_kernels.field_kernel``): the exact
eq. 6 cost between ``source`` and every cell. The cost of a move is symmetric
in ``|dz|`` and the move graph is symmetric, so one field serves routes *to*
and *from* its source. :func:`route_from_field` reads a route out of it by
descending the field, with no search: the optimum (ties broken by move
order, so the cells may differ from another optimal route's, never the cost).

A field depends on the terrain version, the profile's grade limit and
rolling resistance, and the connectivity: not on the truck's mass or power,
so a loaded and an empty truck with the same grade limit and rolling
resistance share one field (:func:`field_key`); the ETA of a route read out
of it is computed for the truck asked about. On a terrain with speed caps
(``Terrain.speed_cap``) the cost ``O * max(1 + |i| / f, v0 / cap)`` depends on
the level speed ``v0`` too, so there the key holds ``v0`` and a loaded and an
empty truck (different ``v0``) need a field each (:attr:`DistanceField.capped`).

Memory: 8 bytes a cell (float64) of the padded grid, ``(rows + 2) x (cols + 2)``:
32 MB for 2000 x 2000 cells.

Where fields live: :func:`fields_of` gives the :class:`FieldSet` kept with a
:class:`~planner.terrain.Terrain` object, beside its move graphs. A new terrain
version is a new object with an empty set, so a field of an older version is
never found for a newer one. :func:`build_fields` fills a set (in threads: the
kernel releases the GIL), within a memory cap.

>>> from planner.search import PlanOptions, plan
>>> t = Terrain(np.array([[0.0, 0.1, 0.2, 0.3]]), locations={"a": (0, 0), "b": (3, 0)})
>>> f = build_field(t, "b")
>>> r = route_from_field(f, t, "a")
>>> r.cells == plan(t, "a", "b", options=PlanOptions(algorithm="exact")).cells, r.method
(True, 'field')
>>> route_from_field(f, t, "a", reverse=True).cells
((3, 0), (2, 0), (1, 0), (0, 0))
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner import field_kernels
from planner.errors import GoalBlocked, InvalidOptions, StartBlocked, Unreachable
from planner.graph import move_graph
from planner.search import (
    PlanResult,
    Point,
    path_metrics,
    resolve_point,
    route_arrays,
    step_limits,
)
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "BuildReport",
    "DistanceField",
    "FieldKey",
    "FieldSet",
    "build_field",
    "build_fields",
    "field_bytes",
    "field_key",
    "field_kinds",
    "fields_of",
    "route_from_field",
]

log = logging.getLogger(__name__)

FieldKey = tuple[Cell, float, float, int] | tuple[Cell, float, float, int, float]
"""``(source cell, grade limit, rolling resistance, connectivity)``, plus the level speed
``v0`` (m/s) on a terrain with speed caps: what a field depends on beside the terrain
version."""


def _cost_key(profile: VehicleProfile, capped: bool) -> tuple[float, ...]:
    """What of ``profile`` a field's costs depend on (``capped``: on a terrain with caps)."""
    key = (float(profile.grade_limit), float(profile.rolling_resistance))
    return (*key, float(profile.v0_mps)) if capped else key


def field_key(source: Cell, profile: VehicleProfile, connectivity: int = 8, *,
              capped: bool = False) -> FieldKey:
    """The key of the field of ``source`` that serves ``profile``.

    ``capped``: for a terrain with speed caps, where the key also holds ``v0``
    (default False: the key of a terrain without caps).
    """
    cell = (int(source[0]), int(source[1]))
    grade, f = float(profile.grade_limit), float(profile.rolling_resistance)
    if capped:
        return cell, grade, f, int(connectivity), float(profile.v0_mps)
    return cell, grade, f, int(connectivity)


def field_kinds(profiles: Iterable[VehicleProfile], terrain: Terrain) -> list[VehicleProfile]:
    """The first of ``profiles`` of each distinct field cost on ``terrain``, in order.

    One per (grade limit, rolling resistance); on a terrain with speed caps one
    per level speed too, so a loaded and an empty truck are two kinds there.
    """
    capped = terrain.speed_cap is not None
    kinds: dict[tuple[float, ...], VehicleProfile] = {}
    for p in profiles:
        kinds.setdefault(_cost_key(p, capped), p)
    return list(kinds.values())


def field_bytes(terrain: Terrain) -> int:
    """The memory of one field of ``terrain`` (8 bytes a cell of the padded grid)."""
    return (terrain.rows + 2) * (terrain.cols + 2) * 8


@dataclass(frozen=True, eq=False)
class DistanceField:
    """The exact cost between ``source`` and every cell, for one terrain version and profile.

    ``cost`` is over the padded flat grid of the profile's move graph
    (``inf``: not reachable from ``source``), read-only; ``name`` is the
    location's name where the source is one; ``build_ms`` and ``expanded``
    say what building it took. ``capped``: built on a terrain with speed caps,
    so the costs are for ``profile.v0_mps`` as well (the field serves only
    profiles of that level speed).
    """

    source: Cell
    profile: VehicleProfile
    connectivity: int
    terrain_version: str
    cost: NDArray[np.float64] = field(repr=False)
    build_ms: float
    expanded: int
    name: str | None = None
    capped: bool = False

    @property
    def key(self) -> FieldKey:
        return field_key(self.source, self.profile, self.connectivity, capped=self.capped)

    @property
    def nbytes(self) -> int:
        return int(self.cost.nbytes)

    def serves(self, profile: VehicleProfile, connectivity: int) -> bool:
        """Whether the field's costs are ``profile``'s (same grade limit, rolling resistance,
        and where :attr:`capped` the same level speed)."""
        return (_cost_key(self.profile, self.capped) == _cost_key(profile, self.capped)
                and self.connectivity == connectivity)

    def cost_basis(self) -> str:
        """What the costs are for, in words (for error messages)."""
        basis = (f"grade limit {self.profile.grade_limit:g} and rolling resistance "
                 f"{self.profile.rolling_resistance:g}")
        return basis + (f" and level speed {self.profile.v0_mps:g} m/s (speed caps)"
                        if self.capped else "")

    def cost_from(self, terrain: Terrain, cell: Cell) -> float:
        """The optimal cost between ``cell`` and the source (``inf`` if unreachable)."""
        graph = move_graph(terrain, self.profile.grade_limit, self.connectivity)
        return float(self.cost[graph.index(*cell)])

    def describe(self) -> dict[str, object]:
        """What a listing shows of the field (no costs)."""
        return {"source": self.name or list(self.source), "cell": list(self.source),
                "grade_limit": self.profile.grade_limit,
                "rolling_resistance": self.profile.rolling_resistance,
                "connectivity": self.connectivity, "terrain_version": self.terrain_version,
                "mb": round(self.nbytes / 1e6, 3), "build_ms": round(self.build_ms, 3),
                "expanded": self.expanded,
                **({"v0_mps": self.profile.v0_mps} if self.capped else {})}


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
    cost, expanded = field_kernels.field_kernel(
        graph.z, graph.moves, graph.offsets, graph.step_xy, graph.width, graph.cell_x,
        graph.cell_y, graph.index(*cell), 1.0 / profile.rolling_resistance, graph.inv_cap,
        profile.v0_mps, graph.connectivity == 8)
    cost.setflags(write=False)
    return DistanceField(cell, profile, connectivity, terrain.version, cost,
                         (time.perf_counter() - t0) * 1e3, int(expanded),
                         source if isinstance(source, str) else None,
                         capped=graph.inv_cap is not None)


def route_from_field(f: DistanceField, terrain: Terrain, point: Point,
                     profile: VehicleProfile | None = None, *,
                     reverse: bool = False) -> PlanResult:
    """The optimal route from ``point`` to the field's source (``reverse``: from the source
    to ``point``), read out of ``f`` with no search.

    ``profile`` (default the field's) is the truck the ETA is for; it must share
    the field's grade limit and rolling resistance (and, on a terrain with speed
    caps, its level speed). The cost is the same both ways (symmetric), the ETA
    is not (uphill and downhill speeds differ). ``nodes_expanded`` is 0 and
    ``optimal_cost`` the cost.

    Raises
    ------
    InvalidOptions
        ``f`` was built on another terrain version, or for another grade limit
        or rolling resistance (or capped level speed) than ``profile``'s.
    UnknownLocation, OutOfBounds, StartBlocked, GoalBlocked, Unreachable
        For ``point`` (the start, or with ``reverse`` the goal), as :func:`planner.plan` does.
    """
    t0 = time.perf_counter()
    profile = profile or f.profile
    if f.terrain_version != terrain.version:
        raise InvalidOptions(f"the field of {f.source} was built on terrain "
                             f"{f.terrain_version}, not {terrain.version}", field="field")
    if not f.serves(profile, f.connectivity):
        raise InvalidOptions(f"the field of {f.source} is for {f.cost_basis()}, not "
                             f"{profile.name}'s", field="profile")
    role = "goal" if reverse else "start"
    cell = resolve_point(terrain, point, field=role)
    if terrain.blocked[cell[1], cell[0]]:
        blocked = GoalBlocked if reverse else StartBlocked
        raise blocked(f"{role} cell {cell} is blocked", field=role)
    graph = move_graph(terrain, f.profile.grade_limit, f.connectivity)
    path = field_kernels.field_path_kernel(graph.z, graph.moves, graph.offsets, graph.step_xy,
                                           1.0 / f.profile.rolling_resistance, graph.inv_cap,
                                           f.profile.v0_mps, f.cost, graph.index(*cell),
                                           graph.index(*f.source))
    if path.size == 0:
        raise Unreachable(f"no route between {cell} and {f.source} with {f.connectivity} moves"
                          f" and grades up to {f.profile.grade_limit * 100:g} %", field=role)
    cost = float(f.cost[path[0]])
    if reverse:
        path = path[::-1]
    cells, world = route_arrays(terrain, graph, path)
    length, _, eta, max_grade = path_metrics(terrain, cells, profile)
    return PlanResult(
        path=cells, points=world, length_m=length, cost=cost, eta_s=eta,
        max_grade_pct=max_grade, nodes_expanded=0,
        plan_ms=(time.perf_counter() - t0) * 1e3, algorithm="exact", optimal=True, alpha=0.0,
        heuristic="field", terrain_version=terrain.version, profile=profile.name,
        method="field", optimal_cost=cost, speed_limits=step_limits(terrain, cells))


class FieldSet:
    """The distance fields of one terrain version, looked up by :func:`field_key`.

    Safe to read from any thread while another adds (one lock around the map);
    a field once added is never changed or removed while the set lives.
    Whether the version has speed caps (so which form of key :meth:`get` looks
    up) is learnt from the first field added: every field of one version
    agrees.
    """

    def __init__(self, terrain_version: str) -> None:
        self.terrain_version = terrain_version
        self._lock = threading.Lock()
        self._fields: dict[FieldKey, DistanceField] = {}
        self._capped = False

    def add(self, f: DistanceField) -> None:
        """Keep ``f``; raises ``ValueError`` for a field of another terrain version (or
        one that disagrees with the fields already kept about speed caps)."""
        if f.terrain_version != self.terrain_version:
            raise ValueError(f"field of terrain {f.terrain_version} added to the fields of "
                             f"{self.terrain_version}")
        with self._lock:
            if self._fields and f.capped != self._capped:
                raise ValueError(f"field of {f.source} (capped={f.capped}) added to fields of "
                                 f"terrain {self.terrain_version} with capped={self._capped}")
            self._capped = f.capped
            self._fields[f.key] = f

    def get(self, cell: Cell, profile: VehicleProfile,
            connectivity: int = 8) -> DistanceField | None:
        """The field of ``cell`` that serves ``profile``, if built."""
        with self._lock:
            return self._fields.get(field_key(cell, profile, connectivity,
                                              capped=self._capped))

    def serving(self, profile: VehicleProfile, connectivity: int = 8) -> list[DistanceField]:
        """Every field that serves ``profile`` (the landmarks of a landmark search)."""
        with self._lock:
            return [f for f in self._fields.values() if f.serves(profile, connectivity)]

    def __iter__(self) -> Iterator[DistanceField]:
        with self._lock:
            return iter(list(self._fields.values()))

    def __len__(self) -> int:
        with self._lock:
            return len(self._fields)

    @property
    def nbytes(self) -> int:
        return sum(f.nbytes for f in self)


def fields_of(terrain: Terrain) -> FieldSet:
    """The :class:`FieldSet` kept with ``terrain`` (empty until fields are built for it)."""
    found: FieldSet | None = terrain._derived.get("fields")
    if found is None:
        found = terrain._derived.setdefault("fields", FieldSet(terrain.version))
    return found


@dataclass
class BuildReport:
    """What :func:`build_fields` did: the fields built, skipped for memory, failed; its time."""

    built: list[DistanceField] = field(default_factory=list)
    skipped: list[tuple[Point, str]] = field(default_factory=list)
    """``(source, reason)`` of each field not built: over the memory cap, a blocked
    source, stopped."""
    wall_ms: float = 0.0

    @property
    def nbytes(self) -> int:
        return sum(f.nbytes for f in self.built)


Progress = Callable[[int, int, DistanceField], None]
"""``progress(done, total, field)`` after each field."""


def build_fields(terrain: Terrain, sources: Sequence[Point], profiles: Sequence[VehicleProfile],
                 *, connectivity: int = 8, threads: int = 2, max_bytes: int | None = None,
                 into: FieldSet | None = None, progress: Progress | None = None,
                 stop: threading.Event | None = None,
                 keep: Callable[[DistanceField], DistanceField] | None = None) -> BuildReport:
    """Build the field of every source for every distinct :func:`field_key` of ``profiles``
    (one per :func:`field_kinds`: with speed caps, loaded and empty trucks are two).

    Fields go into ``into`` (default :func:`fields_of` the terrain) as each is
    done, so a reader may use the first before the last is built. Sources are
    taken in order; a field that would take the set's memory past ``max_bytes``
    is skipped, as is one whose source cell is blocked (listed in the report,
    never raised). ``threads`` fields are built at once. ``stop`` set: no
    further field is started. ``keep(field)``, if given, returns the field to
    add in its place (e.g. the same costs moved to shared memory).

    Raises
    ------
    UnknownLocation, OutOfBounds
        For a source that is not on the terrain (before anything is built).
    """
    t0 = time.perf_counter()
    into = into if into is not None else fields_of(terrain)
    if into.terrain_version != terrain.version:
        raise ValueError(f"fields of terrain {into.terrain_version} cannot take terrain "
                         f"{terrain.version}'s")
    cells = [(s, resolve_point(terrain, s, field="source")) for s in sources]
    kinds = field_kinds(profiles, terrain)
    report = BuildReport()
    budget = None if max_bytes is None else max_bytes - into.nbytes
    todo: list[tuple[Point, VehicleProfile]] = []
    for source, cell in cells:
        for p in kinds:
            if into.get(cell, p, connectivity) is not None:
                continue
            if terrain.blocked[cell[1], cell[0]]:
                report.skipped.append((source, "blocked"))
                continue
            if budget is not None and budget < field_bytes(terrain):
                report.skipped.append((source, "memory cap"))
                continue
            if budget is not None:
                budget -= field_bytes(terrain)
            todo.append((source, p))
    lock = threading.Lock()

    def one(job: tuple[Point, VehicleProfile]) -> None:
        source, p = job
        if stop is not None and stop.is_set():
            with lock:
                report.skipped.append((source, "stopped"))
            return
        f = build_field(terrain, source, p, connectivity=connectivity)
        if keep is not None:
            f = keep(f)
        into.add(f)
        with lock:
            report.built.append(f)
            done = len(report.built)
        if progress is not None:
            progress(done, len(todo), f)

    if threads <= 1 or len(todo) <= 1:
        for job in todo:
            one(job)
    else:
        with ThreadPoolExecutor(max_workers=threads,
                                thread_name_prefix="pitdispatch-fields") as ex:
            list(ex.map(one, todo))
    report.wall_ms = (time.perf_counter() - t0) * 1e3
    return report
