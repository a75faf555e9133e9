"""The one encoder of a :class:`~dispatcher.protocol.Route` (its JSON built from two parts),
and a decoder that validates each distinct planned part once (:class:`RouteReader`).

A Route is mostly its planned part (``algorithm`` ... ``gap_pct``, the
waypoints above all), which is the same for every message that one plan
answers: each reply a cached plan serves, each revision of a task leg that
did not change. :func:`planned_part` encodes that part once, on the planning
thread; :func:`route_json` puts the per-message fields (header, ids, terrain
version, ``cache_hit``) around it. The result is exactly ``encode(route)``
for the Route with those fields (tested against pydantic).

Ids are not escaped: :func:`route_json` takes only ids that passed the
protocol's id pattern (letters, digits, ``_ . : -``), a leg name and a
terrain version (hex digits), which JSON needs no escaping for.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np
import pydantic_core
from numpy.typing import NDArray
from pydantic import ConfigDict, ValidationError, create_model

from dispatcher.protocol.messages import MAX_SPEED_MPS, Route, decode

__all__ = ["PlannedRoute", "RouteReader", "planned_part", "route_json", "stamp_json"]


class PlannedRoute(Protocol):
    """What :func:`planned_part` reads (a :class:`planner.search.PlanResult` has it)."""

    @property
    def algorithm(self) -> str: ...
    @property
    def profile(self) -> str: ...
    @property
    def optimal(self) -> bool: ...
    @property
    def points(self) -> NDArray[np.float64]: ...
    @property
    def length_m(self) -> float: ...
    @property
    def cost(self) -> float: ...
    @property
    def planned_eta_s(self) -> float: ...
    @property
    def cruise_eta_s(self) -> float | None: ...
    @property
    def max_grade_pct(self) -> float: ...
    @property
    def nodes_expanded(self) -> int: ...
    @property
    def plan_ms(self) -> float: ...
    @property
    def method(self) -> str: ...
    @property
    def optimal_cost(self) -> float | None: ...
    @property
    def gap_pct(self) -> float | None: ...
    @property
    def drivable(self) -> bool | None: ...
    @property
    def search_cost(self) -> float | None: ...
    @property
    def speed_limits_mps(self) -> Sequence[float | None] | None: ...
    @property
    def min_turn_radius_m(self) -> float | None: ...
    @property
    def tight_turns(self) -> Sequence[Turn] | None: ...


class Turn(Protocol):
    """A tight turn (the planner's or the protocol's ``TightTurn``)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def radius_m(self) -> float: ...


def planned_part(result: PlannedRoute) -> bytes:
    """The JSON members ``"algorithm": ... "method": ...`` (and ``optimal_cost``, ``gap_pct``
    where known) of a Route, without braces.

    Raises
    ------
    ValueError
        A value JSON cannot carry (a non-finite float), or no waypoint.
    """
    if not len(result.points):
        raise ValueError("a route has at least one waypoint")
    values: dict[str, Any] = {
        "algorithm": result.algorithm, "profile": result.profile,
        "optimal": bool(result.optimal), "waypoints": result.points.tolist(),
        "length_m": float(result.length_m), "cost": float(result.cost),
        "eta_s": float(result.planned_eta_s)}
    if result.cruise_eta_s is not None:  # Route's field order: encode() writes the same bytes
        values["cruise_eta_s"] = float(result.cruise_eta_s)
    values.update({"max_grade_pct": float(result.max_grade_pct),
                   "nodes_expanded": int(result.nodes_expanded),
                   "plan_ms": float(result.plan_ms), "method": result.method})
    if result.optimal_cost is not None:
        values["optimal_cost"] = float(result.optimal_cost)
        values["gap_pct"] = float(result.gap_pct or 0.0)
    if result.drivable:
        values["drivable"] = True
        if result.search_cost is not None:
            values["search_cost"] = float(result.search_cost)
    limits = result.speed_limits_mps
    if limits is not None:
        values["speed_limits_mps"] = list(limits)
    if result.min_turn_radius_m is not None:
        values["min_turn_radius_m"] = float(result.min_turn_radius_m)
    if result.tight_turns:
        values["tight_turns"] = [{"x": float(t.x), "y": float(t.y), "radius_m": float(t.radius_m)}
                                 for t in result.tight_turns]
    for name in ("length_m", "cost", "eta_s", "cruise_eta_s", "max_grade_pct", "plan_ms",
                 "optimal_cost", "gap_pct", "search_cost", "min_turn_radius_m"):
        v = values.get(name, 0.0)
        if not (0.0 <= v < float("inf")):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    body = pydantic_core.to_json(values, inf_nan_mode="null")
    points = body[body.index(b',"waypoints":'):body.index(b',"length_m":')]
    if b"null" in points:  # a non-finite coordinate (the only values there are numbers)
        raise ValueError("a waypoint coordinate is not finite")
    if limits is not None:
        if len(limits) != len(result.points) - 1:
            raise ValueError(f"{len(limits)} speed limits for {len(result.points) - 1} steps")
        if not all(v is None or 0.0 < v <= MAX_SPEED_MPS for v in limits):
            raise ValueError("a speed limit is not a positive number of m/s")
    return body[1:-1]


def stamp_json(stamp: datetime) -> str:
    """``stamp`` (aware) as pydantic writes it: ISO 8601 in UTC with a ``Z``."""
    text = stamp.astimezone(UTC).isoformat()
    return text[:-6] + "Z" if text.endswith("+00:00") else text


def route_json(*, sender: str, seq: int, stamp: datetime, route_id: str, revision: int,
               terrain_version: str, planned: bytes, cache_hit: bool,
               request_id: str | None = None, task_id: str | None = None,
               truck_id: str | None = None, leg: str | None = None,
               epoch: int | None = None) -> bytes:
    """The JSON of a Route: these fields around its :func:`planned_part`.

    A route request's reply has ``route_id = "rq-<request_id>"`` and revision 1;
    a task leg's names the task, truck and leg, and with a store its fencing epoch.

    >>> from types import SimpleNamespace as NS
    >>> import numpy as np
    >>> r = NS(algorithm="astar", profile="loaded", optimal=True,
    ...        points=np.array([[0.0, 0.0, 1.0]]),
    ...        length_m=0.0, cost=0.0, planned_eta_s=0.0, cruise_eta_s=0.0, max_grade_pct=0.0,
    ...        nodes_expanded=1,
    ...        plan_ms=0.1, method="search", optimal_cost=None, gap_pct=None, drivable=None,
    ...        speed_limits_mps=None, min_turn_radius_m=None, tight_turns=())
    >>> body = route_json(sender="d1", seq=7, stamp=datetime(2026, 1, 2, tzinfo=UTC),
    ...                   route_id="rq-r1", revision=1, request_id="r1",
    ...                   terrain_version="ab12", planned=planned_part(r), cache_hit=True)
    >>> body[:83]
    b'{"schema_version":1,"header":{"sender":"d1","seq":7,"stamp":"2026-01-02T00:00:00Z"}'
    """
    ids = "".join(f'"{name}":"{value}",' for name, value in (
        ("request_id", request_id), ("task_id", task_id), ("truck_id", truck_id), ("leg", leg))
        if value is not None) + (f'"epoch":{int(epoch)},' if epoch is not None else "")
    head = (f'{{"schema_version":1,"header":{{"sender":"{sender}","seq":{seq},'
            f'"stamp":"{stamp_json(stamp)}"}},"route_id":"{route_id}","revision":{revision},'
            f'{ids}"terrain_version":"{terrain_version}",')
    return b"".join((head.encode(), planned,
                     b',"cache_hit":true}' if cache_hit else b',"cache_hit":false}'))


_HEAD = ("schema_version", "header", "route_id", "revision", "request_id", "task_id",
         "truck_id", "leg", "epoch")
_RouteHead = create_model(  # the per-message fields of a Route, as Route declares them
    "_RouteHead", __config__=ConfigDict(frozen=True, extra="forbid"),
    **{name: (Route.model_fields[name].annotation, Route.model_fields[name])  # type: ignore[call-overload]
       for name in _HEAD})


class RouteReader:
    """Decode Routes, validating each distinct planned part once.

    A fleet receives the same few routes again and again, each with its own
    header and ids. :meth:`decode` validates a message in full the first time
    its part from ``terrain_version`` on is seen, and afterwards only its
    head (header, ids, revision) against that validated template: the same
    :class:`~dispatcher.protocol.Route` as ``decode(Route, payload)``, for a
    fraction of the cost (the waypoints are most of a route). A payload laid
    out otherwise (another encoder's field order), or whose head does not
    validate on its own, is decoded in full, so the outcome is always
    ``decode``'s.
    At most ``max_entries`` templates are kept.

    Raises
    ------
    pydantic.ValidationError
        From :meth:`decode`, as ``decode(Route, payload)`` would.
    """

    def __init__(self, max_entries: int = 256) -> None:
        self.max_entries = max_entries
        self._templates: dict[bytes, Route] = {}

    def decode(self, payload: bytes) -> Route:
        cut = payload.find(b',"terrain_version":')
        if cut < 0:
            return decode(Route, payload)
        tail = payload[cut:]
        template = self._templates.get(tail)
        if template is None:
            route = decode(Route, payload)
            if len(self._templates) >= self.max_entries:
                self._templates.clear()
            self._templates[tail] = route
            return route
        try:
            head = _RouteHead.model_validate_json(payload[:cut] + b"}")
        except ValidationError:  # decoded in full: the same error (or none) as pydantic's
            return decode(Route, payload)
        return template.model_copy(update={name: getattr(head, name) for name in _HEAD})
