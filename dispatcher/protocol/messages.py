"""Wire messages: pydantic v2 models, frozen, ``extra="forbid"``, JSON on the wire.

Every message carries ``schema_version: 1``; every message a pitdispatch
component publishes carries a :class:`Header` (sender id, per-sender
increasing ``seq``, UTC timestamp). On what clients send (RouteRequest,
HaulTask, TerrainUpdate) the header is optional. Units are in field names.
No numpy types: only plain ints, floats, strings and tuples.

Every number the dispatcher decodes is finite and bounded (the ``MAX_*``
constants below, generous beyond any real mine; a terrain op's ``z_m`` is
bounded by what it makes of a cell, when it is applied): a value past them is
garbage, refused when the message is decoded (a ``ValidationError``, so
``bad_request``), instead of failing later, deep in the service, as
``internal`` (an int past 64 bits handed to the search kernel, a point so far
off that dividing it by the cell size overflows). Values inside the bounds
but off the site's grid stay valid messages: the grid answers them
``out_of_bounds``. The dispatcher's own outputs (Route, Metrics) are not
bounded beyond being finite.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
)

from dispatcher.protocol.errors import Error
from dispatcher.protocol.keys import ID_PATTERN

__all__ = [
    "ALGORITHMS",
    "HaulTask",
    "Header",
    "Message",
    "Metrics",
    "Percentiles",
    "Point",
    "Region",
    "Route",
    "RouteRequest",
    "TaskState",
    "TaskStatus",
    "TerrainOp",
    "TerrainUpdate",
    "TightTurn",
    "TripReport",
    "TruckState",
    "TruckStatus",
    "decode",
    "encode",
]

SCHEMA_VERSION: Literal[1] = 1
ALGORITHMS = ("astar", "bidirectional", "improved", "exact")

# -- numeric limits: generous, documented, each the bound of one kind of number ----------
MAX_WORLD_M = 1e8
"""World ``x``, ``y`` in metres, at most this far from 0 either way: the projected
coordinates of any place on Earth fit (UTM northings reach 10,000 km), with room."""
MAX_CELL_INDEX = 10_000_000
"""Cell columns and rows (a point's cell, a rect, a polygon's vertices), at most this far
from 0 either way: a mine is a few tens of km across; 10 M cells are 1,000 km of 0.1 m cells."""
MAX_ELEVATION_M = 1e5
"""Elevations (a truck's ``z``; what a terrain update makes of a cell), at most 100 km from
0 either way: the Earth's surface lies within 11 km of sea level."""
MAX_SPEED_MPS = 100.0
"""A truck's speed, at most 360 km/h: a haul truck tops out near 20 m/s."""
MAX_PAYLOAD_T = 1000.0
"""A load, at most 1000 t: the largest haul trucks carry about 450 t."""
MAX_DURATION_S = 1e8
"""A leg's or a task's time, at most about three years: a leg across a mine takes minutes."""
MAX_LENGTH_M = 1e7
"""A leg's length, at most 10,000 km: a leg across a mine is a few km."""
MAX_EXPANSIONS = 1_000_000_000
"""A request's search budget, at most a billion expansions: the site's default is twice the
cells of its grid, and a billion runs far past any plan timeout. (The search kernel takes a
64-bit budget: one past 2**63 failed there, as ``internal``.)"""
MAX_COUNTER = 2**63 - 1
"""Sequence numbers and revisions, at most a signed 64-bit integer; each grows by one."""

Id = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
WorldM = Annotated[float, Field(ge=-MAX_WORLD_M, le=MAX_WORLD_M, allow_inf_nan=False)]
CellIndex = Annotated[int, Field(ge=-MAX_CELL_INDEX, le=MAX_CELL_INDEX)]
CellCoord = Annotated[float, Field(ge=-MAX_CELL_INDEX, le=MAX_CELL_INDEX, allow_inf_nan=False)]
ElevationM = Annotated[float, Field(ge=-MAX_ELEVATION_M, le=MAX_ELEVATION_M,
                                    allow_inf_nan=False)]
SpeedMps = Annotated[float, Field(ge=0, le=MAX_SPEED_MPS, allow_inf_nan=False)]
PayloadT = Annotated[float, Field(ge=0, le=MAX_PAYLOAD_T, allow_inf_nan=False)]
DurationS = Annotated[float, Field(ge=0, le=MAX_DURATION_S, allow_inf_nan=False)]
LengthM = Annotated[float, Field(ge=0, le=MAX_LENGTH_M, allow_inf_nan=False)]
Seq = Annotated[int, Field(ge=0, le=MAX_COUNTER)]
Revision = Annotated[int, Field(ge=1, le=MAX_COUNTER)]


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    schema_version: Literal[1] = SCHEMA_VERSION


class Header(BaseModel):
    """Who sent a message, its place in that sender's sequence, and when (UTC)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sender: Id
    seq: Seq
    stamp: AwareDatetime

    @field_validator("stamp")
    @classmethod
    def _utc(cls, v: datetime) -> datetime:
        try:
            return v.astimezone(UTC)
        except OverflowError:  # year 1 or 9999 with an offset; pydantic wraps only ValueError
            raise ValueError(f"stamp {v.isoformat()} is out of range in UTC") from None


# -- points -------------------------------------------------------------------
class Point(BaseModel):
    """Exactly one of: ``{"location": "crusher"}`` (a named location of the site),
    ``{"x": 120.0, "y": 40.0}`` (world metres, snapped to the nearest cell centre)
    or ``{"cell": [col, row]}``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    location: Id | None = None
    x: WorldM | None = None
    y: WorldM | None = None
    cell: tuple[CellIndex, CellIndex] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Point:
        forms = (self.location is not None, self.x is not None or self.y is not None,
                 self.cell is not None)
        if sum(forms) != 1 or (forms[1] and (self.x is None or self.y is None)):
            raise ValueError('a point is one of {"location": name}, {"x": m, "y": m} or '
                             '{"cell": [col, row]}')
        return self


# -- requests and routes ----------------------------------------------------------
class RouteRequest(Message):
    """Ask for one route (query on ``mine/{site}/plan``); the reply is a Route or an Error.

    ``timeout_s``: how long the client waits for the answer. The dispatcher does
    not start planning a request whose time (capped by its own limit) has run
    out while it waited in the queue: it answers ``timeout`` instead.
    """

    header: Header | None = None
    request_id: Id
    start: Point
    goal: Point
    profile: Id = "loaded"
    algorithm: Literal["astar", "bidirectional", "improved", "exact"] | None = None
    alpha: Fraction | Literal["dynamic"] | None = None
    heuristic: Literal["eq7", "elevation"] | None = None
    max_expansions: int | None = Field(default=None, gt=0, le=MAX_EXPANSIONS)
    timeout_s: float | None = Field(default=None, gt=0, le=3600, allow_inf_nan=False)
    mode: Literal["grid", "roads"] | None = None
    """``grid``: a search over the terrain's cells; ``roads``: over the site's road graph
    (the legs to the nearest road nodes searched); None: the site's ``[planner] mode``."""


Leg = Literal["to_origin", "haul"]


class TightTurn(BaseModel):
    """A place on a drivable route where no curve of the truck's turning radius fits."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    x: Finite
    y: Finite
    radius_m: NonNegative
    """The radius the route turns with there (below the truck's ``turning_radius_m``)."""


class Route(Message):
    """A planned route. ``revision`` grows when the same ``route_id`` is re-planned.

    A ``drivable`` route's waypoints are a polyline a truck can steer (any-angle
    straights and curves no tighter than its turning radius, resampled every few
    metres, z from the terrain: :mod:`planner.drivable`), and its length, cost,
    ETA and grade are the polyline's; otherwise they are the grid cells' centres.
    """

    header: Header
    route_id: Id
    revision: int = Field(ge=1)
    request_id: Id | None = None
    task_id: Id | None = None
    truck_id: Id | None = None
    leg: Leg | None = None
    epoch: Revision | None = None
    """A task leg's fencing epoch (up by one each time another dispatcher, or this one
    after a restart, takes the task over); a truck may ignore a lower one than it has seen."""
    terrain_version: str
    algorithm: str
    profile: str
    optimal: bool
    waypoints: tuple[tuple[Finite, Finite, Finite], ...] = Field(min_length=1)
    length_m: NonNegative
    cost: NonNegative
    eta_s: NonNegative
    """The planned travel time from standstill to standstill: slope speeds, the road's
    limits, and the truck's acceleration and braking (:mod:`planner.motion`)."""
    cruise_eta_s: NonNegative | None = None
    """The travel time at cruise speeds, no acceleration or braking: what the search
    minimised (``cost / v0``); absent from older senders."""
    max_grade_pct: NonNegative
    nodes_expanded: int = Field(ge=0)
    plan_ms: NonNegative
    method: Literal["search", "field", "landmarks"] = "search"
    """How the route was answered: a search, a read-out of a distance field, or A*
    with distance fields as landmarks (the last two are exact)."""
    optimal_cost: NonNegative | None = None
    """The proven optimal ``cost`` of the same route, where a distance field covers
    an endpoint (None: not known)."""
    gap_pct: NonNegative | None = None
    """``(cost - optimal_cost) / optimal_cost`` in %, where ``optimal_cost`` is known (for a
    drivable route, of the grid path the search found, against the grid optimum)."""
    drivable: Literal[True] | None = None
    """Set when ``waypoints`` is a drivable polyline (see the class docstring)."""
    search_cost: NonNegative | None = None
    """For a drivable route: the cost of the grid path the search found, which
    ``optimal_cost`` and ``gap_pct`` compare (``cost`` is the polyline's, and may be
    below the grid optimum: a polyline cuts the grid's corners)."""
    speed_limits_mps: tuple[SpeedMps | None, ...] | None = None
    """The speed limit of each step between waypoints (one fewer than the waypoints; None:
    no limit on that step); absent: no limits on the route. Trucks drive
    ``min(slope speed, limit)``, which the ETA counts."""
    min_turn_radius_m: NonNegative | None = None
    """The tightest turn of a drivable route (circumradius of three consecutive waypoints
    at least 1 m apart, away from its first and last 30 m); absent: no turn."""
    tight_turns: tuple[TightTurn, ...] | None = None
    """Where a drivable route turns tighter than the truck's turning radius (a hairpin
    no curve fits), said rather than hidden."""
    cache_hit: bool = False
    cancelled: Literal[True] | None = None
    """Set on the last revision of a leg whose task was cancelled: the truck stops where it
    is and drops the task. Its one waypoint is the truck's last reported position (the
    leg's start if it never reported); length, cost and ETA are 0."""

    @property
    def planned_eta_s(self) -> float:
        """``eta_s`` (the name :class:`~dispatcher.protocol.route_body.PlannedRoute` reads)."""
        return self.eta_s

    @model_validator(mode="after")
    def _limits_per_step(self) -> Route:
        if self.speed_limits_mps is not None and (
                len(self.speed_limits_mps) != len(self.waypoints) - 1):
            raise ValueError(f"speed_limits_mps has {len(self.speed_limits_mps)} values for "
                             f"{len(self.waypoints) - 1} steps")
        return self

    @property
    def points(self) -> NDArray[np.float64]:
        """The waypoints as an ``(n, 3)`` array (what :func:`~dispatcher.protocol.route_body.
        planned_part` reads, so a decoded route can be encoded again)."""
        return np.asarray(self.waypoints, dtype=np.float64).reshape(-1, 3)


# -- tasks --------------------------------------------------------------------------
class HaulTask(Message):
    """A haul: go to ``origin`` (empty), load, haul to ``destination`` (loaded).

    ``task_id`` is the client's idempotency key: a repeat with the same
    content is not planned again; one with different content is refused
    (``conflict``). With ``truck_id`` null the dispatcher picks the idle,
    alive truck with the smallest ETA to the origin.
    """

    header: Header | None = None
    task_id: Id
    origin: Point
    destination: Point
    truck_id: Id | None = None
    payload_t: PayloadT = 0.0
    priority: int = Field(default=0, ge=0, le=100)

    def content_key(self) -> str:
        """The task's content without the header: equal for a harmless repeat."""
        return self.model_dump_json(exclude={"header"})


TaskState = Literal["accepted", "planned", "assigned", "in_progress", "done", "failed"]


class TaskStatus(Message):
    """Where a task stands; ``error`` is set exactly when ``status == "failed"``."""

    header: Header
    task_id: Id
    status: TaskState
    truck_id: Id | None = None
    route_ids: tuple[Id, ...] = ()
    eta_s: DurationS | None = None
    error: Error | None = None
    epoch: Revision | None = None
    """The task's fencing epoch in the dispatchers' store (None without one): the
    status with the higher epoch is the one that stands."""

    @model_validator(mode="after")
    def _error_iff_failed(self) -> TaskStatus:
        if (self.status == "failed") != (self.error is not None):
            raise ValueError("a TaskStatus has an error exactly when its status is 'failed'")
        return self


# -- trucks -------------------------------------------------------------------------
TruckStatus = Literal["idle", "to_origin", "queued", "loading", "hauling", "dumping", "offline"]


class TruckState(Message):
    """A truck's report of itself (``mine/{site}/trucks/{id}/state``)."""

    header: Header
    truck_id: Id
    x: WorldM
    y: WorldM
    z: ElevationM = 0.0
    speed_mps: SpeedMps = 0.0
    status: TruckStatus = "idle"
    loaded: bool = False
    payload_t: PayloadT = 0.0
    task_id: Id | None = None
    route_id: Id | None = None
    revision: Revision | None = None
    progress: Fraction = 0.0
    distance_m: LengthM | None = None
    """How far along its route's waypoints it is, in metres (3-D): what the traffic
    manager's clearances count (None: not said; ``progress`` times the route's length
    is then used)."""
    last_task: Id | None = None
    """The last task whose load this truck has dumped: proof it is done, even when every
    TripReport of the task was lost (a cut of the truck's or the dispatcher's link)."""

    def done_with(self, task_id: str) -> bool:
        """Whether this state shows the truck done with ``task_id``: idle, empty, on no task.

        A truck publishes ``dumping`` (loaded) and then, once the load is out,
        ``idle`` with no task; one that already reports another task has
        finished this one too. A task is ``done`` on such a state after its
        haul leg's TripReport.
        """
        if self.task_id is not None and self.task_id != task_id:
            return True
        return self.status == "idle" and not self.loaded and self.task_id is None


class TripReport(Message):
    """One completed leg: planned ``eta_s`` beside the simulated ``travel_time_s``."""

    header: Header
    truck_id: Id
    route_id: Id
    revision: Revision
    task_id: Id | None = None
    leg: Leg | None = None
    loaded: bool
    planned_eta_s: DurationS
    travel_time_s: DurationS
    length_m: LengthM


# -- terrain updates -------------------------------------------------------------------
MAX_POLYGON_VERTICES = 1000
"""Vertices of one polygon in a TerrainUpdate, at most."""
MAX_UPDATE_VERTICES = 5000
"""Polygon vertices of one TerrainUpdate in all, at most."""


class Region(BaseModel):
    """Cells to change: an inclusive rectangle ``[c0, r0, c1, r1]`` or a polygon in cell units.

    A polygon's vertices are ``(col, row)`` coordinates; a cell belongs to it
    when its centre lies inside. At most :data:`MAX_POLYGON_VERTICES` (the work
    of applying a polygon grows with its vertices times the cells it spans:
    0.17 s for 2,000 vertices over 14,000 cells of the demo pit).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")
    rect: tuple[CellIndex, CellIndex, CellIndex, CellIndex] | None = None
    polygon: tuple[tuple[CellCoord, CellCoord], ...] | None = Field(
        default=None, max_length=MAX_POLYGON_VERTICES)

    @model_validator(mode="after")
    def _one_shape(self) -> Region:
        if (self.rect is None) == (self.polygon is None):
            raise ValueError("a region is exactly one of 'rect' or 'polygon'")
        if self.rect is not None:
            c0, r0, c1, r1 = self.rect
            if c1 < c0 or r1 < r0:
                raise ValueError("rect is [c0, r0, c1, r1] with c0 <= c1 and r0 <= r1")
        if self.polygon is not None and len(self.polygon) < 3:
            raise ValueError("a polygon needs at least 3 vertices")
        return self


class TerrainOp(BaseModel):
    """One change: ``block``, ``unblock``, ``set_z`` (to ``z_m``) or ``add_z`` (by ``z_m``).

    ``z_m`` is only required to be finite here: what an op makes of a cell
    (``add_z`` depends on the cell) is held to :data:`MAX_ELEVATION_M` when
    the update is applied (:func:`dispatcher.terrain_edit.apply_update`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")
    op: Literal["block", "unblock", "set_z", "add_z"]
    region: Region
    z_m: Finite | None = None

    @model_validator(mode="after")
    def _z_for_elevation_ops(self) -> TerrainOp:
        if (self.op in ("set_z", "add_z")) != (self.z_m is not None):
            raise ValueError("z_m is required by set_z and add_z and allowed for nothing else")
        return self


class TerrainUpdate(Message):
    """Operator changes to the terrain, applied in order as one new terrain version."""

    header: Header | None = None
    update_id: Id
    ops: tuple[TerrainOp, ...] = Field(min_length=1, max_length=1000)

    @model_validator(mode="after")
    def _bounded(self) -> TerrainUpdate:
        vertices = sum(len(op.region.polygon or ()) for op in self.ops)
        if vertices > MAX_UPDATE_VERTICES:
            raise ValueError(f"an update has at most {MAX_UPDATE_VERTICES} polygon vertices "
                             f"in all, got {vertices}; split it")
        return self


# -- metrics ----------------------------------------------------------------------------
class Percentiles(BaseModel):
    """Latency summary in milliseconds over a recent window."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    count: int = Field(ge=0)
    p50: NonNegative = 0.0
    p95: NonNegative = 0.0
    p99: NonNegative = 0.0


class Metrics(Message):
    """A dispatcher's counters and latencies, published once a second."""

    header: Header
    dispatcher_id: Id
    uptime_s: NonNegative
    terrain_version: str
    workers: int = Field(ge=0)
    requests: dict[str, int] = {}
    errors: dict[str, int] = {}
    plan_ms: Percentiles
    e2e_ms: Percentiles
    cache_hits: int = Field(ge=0)
    cache_misses: int = Field(ge=0)
    queue_depth: int = Field(ge=0)
    nodes_expanded: int = Field(ge=0)
    routes_published: int = Field(ge=0)
    trucks_alive: int = Field(ge=0)
    tasks_active: int = Field(ge=0)
    plans: dict[str, int] = {}
    """Plans by how they were answered (``search``, ``field``, ``landmarks``)."""
    gap_pct: Percentiles | None = None
    """Routes' cost over the proven optimum, in % (not ms), where a field knows it."""
    fields_ready: int = Field(default=0, ge=0)
    fields_pending: int = Field(default=0, ge=0)
    field_mb: NonNegative = 0.0
    dispatchers_alive: int = Field(default=1, ge=1)
    """Dispatchers whose liveliness tokens this one sees, itself included (so whether it
    shares the trucks with the others yet)."""


M = TypeVar("M", bound=BaseModel)


def encode(message: BaseModel) -> bytes:
    """JSON bytes for the wire (fields left at None are omitted)."""
    return message.model_dump_json(exclude_none=True).encode()


def decode(model: type[M], payload: bytes | str) -> M:
    """Parse and validate a wire payload; raises ``pydantic.ValidationError``."""
    return model.model_validate_json(payload)
