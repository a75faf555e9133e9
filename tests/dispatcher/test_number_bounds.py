"""Numbers out of range are ``bad_request``, never ``internal`` (issue 11, item 6).

Two layers:

- decoding: for each message the dispatcher decodes, hypothesis builds a
  valid message, puts one hostile number (NaN, +-inf, 1e308, 2**63, 10**100,
  -1, 0, ...) in one numeric field, and decodes it from JSON and from Python.
  Either it is refused with a ``ValidationError`` or the value it holds lies
  in the field's documented range (the ``MAX_*`` constants of
  :mod:`dispatcher.protocol.messages`), and the service's next step on it
  (a point to a cell on a grid of 1 cm cells, an update applied, search
  options built) raises only the planner's or the service's own errors;
- end to end: hostile plan requests, haul tasks, truck states, trip reports,
  terrain updates and task statuses sent to a real Dispatcher on an
  InMemoryBus; each answer or status is ``bad_request``, and the
  dispatcher's ``pitdispatch_errors_total`` counts no ``internal``.

Synchronisation: the in-memory bus delivers one session's puts in order on
the dispatcher's delivery thread, which posts them to the control inbox in
order, and a direct queryable runs on the querier's thread; so once the
status of a haul task sent last has arrived, everything sent before has been
handled and counted. Waits are on a condition with a deadline.
"""

from __future__ import annotations

import copy
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from dispatcher.errors import DispatchError, to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.points import cell_of_point
from dispatcher.pool import ThreadPool
from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    Point,
    RouteRequest,
    TaskStatus,
    TerrainUpdate,
    TripReport,
    TruckState,
    decode,
)
from dispatcher.protocol.messages import (
    MAX_CELL_INDEX,
    MAX_COUNTER,
    MAX_DURATION_S,
    MAX_ELEVATION_M,
    MAX_EXPANSIONS,
    MAX_LENGTH_M,
    MAX_PAYLOAD_T,
    MAX_SPEED_MPS,
    MAX_WORLD_M,
)
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.site import builtin_site
from dispatcher.terrain_edit import apply_update
from dispatcher.transport import InMemoryBus
from planner import Terrain
from planner.errors import PlannerError

TIMEOUT = 10.0  # the longest any one condition is waited for
KEYS = Keys()
SITE = builtin_site("demo")
FINE = Terrain(np.zeros((3, 4)), cell_x=0.01, cell_y=0.01, locations={"crusher": (1, 1)})
"""1 cm cells: dividing a far-off point by the cell size is where a huge x overflows."""

HOSTILE: tuple[Any, ...] = (
    math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308, 5e-324, -0.0,
    2**63, -(2**63) - 1, 10**100, -(10**100), -1, 0, 0.5)

Range = tuple[float, float, bool]  # low, high, low bound excluded
RANGES: dict[str, Range] = {
    "schema_version": (1, 1, False),
    "header.seq": (0, MAX_COUNTER, False),
    "x": (-MAX_WORLD_M, MAX_WORLD_M, False),
    "y": (-MAX_WORLD_M, MAX_WORLD_M, False),
    "z": (-MAX_ELEVATION_M, MAX_ELEVATION_M, False),
    "cell.*": (-MAX_CELL_INDEX, MAX_CELL_INDEX, False),
    "alpha": (0, 1, False),
    "max_expansions": (1, MAX_EXPANSIONS, False),
    "timeout_s": (0, 3600, True),
    "payload_t": (0, MAX_PAYLOAD_T, False),
    "priority": (0, 100, False),
    "speed_mps": (0, MAX_SPEED_MPS, False),
    "revision": (1, MAX_COUNTER, False),
    "progress": (0, 1, False),
    "planned_eta_s": (0, MAX_DURATION_S, False),
    "travel_time_s": (0, MAX_DURATION_S, False),
    "eta_s": (0, MAX_DURATION_S, False),
    "length_m": (0, MAX_LENGTH_M, False),
    "ops.*.region.rect.*": (-MAX_CELL_INDEX, MAX_CELL_INDEX, False),
    "ops.*.region.polygon.*.*": (-MAX_CELL_INDEX, MAX_CELL_INDEX, False),
    "ops.*.z_m": (-math.inf, math.inf, False),  # finite; apply_update bounds the result
}
"""Documented range of every numeric field, by path (points' fields by their last part)."""


# -- valid messages ------------------------------------------------------------------------
def _doc(required: dict[str, st.SearchStrategy[Any]],
         optional: dict[str, st.SearchStrategy[Any]] | None = None) -> st.SearchStrategy[Any]:
    return st.fixed_dictionaries({"schema_version": st.just(1), **required},
                                 optional=optional or {})


WORLD = st.floats(-MAX_WORLD_M, MAX_WORLD_M)
CELL = st.integers(-MAX_CELL_INDEX, MAX_CELL_INDEX)
POINT = st.one_of(st.just({"location": "crusher"}),
                  st.fixed_dictionaries({"x": WORLD, "y": WORLD}),
                  st.tuples(CELL, CELL).map(lambda c: {"cell": list(c)}))
HEADER = st.fixed_dictionaries({
    "sender": st.just("sender-1"), "seq": st.integers(0, MAX_COUNTER),
    "stamp": st.datetimes(datetime(2000, 1, 1), datetime(2100, 1, 1),
                          timezones=st.just(UTC)).map(datetime.isoformat)})
RECT = st.tuples(CELL, CELL, CELL, CELL).map(
    lambda r: [min(r[0], r[2]), min(r[1], r[3]), max(r[0], r[2]), max(r[1], r[3])])
POLYGON = st.lists(st.tuples(st.floats(-MAX_CELL_INDEX, MAX_CELL_INDEX),
                             st.floats(-MAX_CELL_INDEX, MAX_CELL_INDEX)).map(list),
                   min_size=3, max_size=5)
Z = st.floats(-MAX_ELEVATION_M, MAX_ELEVATION_M)
OP = st.one_of(
    st.builds(lambda r: {"op": "block", "region": {"rect": r}}, RECT),
    st.builds(lambda r, z: {"op": "set_z", "region": {"rect": r}, "z_m": z}, RECT, Z),
    st.builds(lambda p, z: {"op": "add_z", "region": {"polygon": p}, "z_m": z}, POLYGON, Z))

MESSAGES: dict[type[BaseModel], st.SearchStrategy[Any]] = {
    RouteRequest: _doc({"request_id": st.just("r1"), "start": POINT, "goal": POINT}, {
        "alpha": st.floats(0, 1), "max_expansions": st.integers(1, MAX_EXPANSIONS),
        "timeout_s": st.floats(1e-3, 3600), "header": HEADER}),
    HaulTask: _doc({"task_id": st.just("t1"), "origin": POINT, "destination": POINT}, {
        "payload_t": st.floats(0, MAX_PAYLOAD_T), "priority": st.integers(0, 100),
        "header": HEADER}),
    TruckState: _doc({"header": HEADER, "truck_id": st.just("truck-1"), "x": WORLD, "y": WORLD}, {
        "z": Z, "speed_mps": st.floats(0, MAX_SPEED_MPS), "payload_t": st.floats(0, MAX_PAYLOAD_T),
        "revision": st.integers(1, MAX_COUNTER), "progress": st.floats(0, 1),
        "loaded": st.booleans()}),
    TripReport: _doc({
        "header": HEADER, "truck_id": st.just("truck-1"), "route_id": st.just("t1.haul"),
        "revision": st.integers(1, MAX_COUNTER), "loaded": st.booleans(),
        "planned_eta_s": st.floats(0, MAX_DURATION_S),
        "travel_time_s": st.floats(0, MAX_DURATION_S), "length_m": st.floats(0, MAX_LENGTH_M)}),
    TaskStatus: _doc({"header": HEADER, "task_id": st.just("t1"),
                      "status": st.sampled_from(["accepted", "planned", "assigned", "done"])},
                     {"eta_s": st.floats(0, MAX_DURATION_S)}),
    TerrainUpdate: _doc({"update_id": st.just("u1"), "ops": st.lists(OP, min_size=1, max_size=3)},
                        {"header": HEADER}),
}


# -- paths -----------------------------------------------------------------------------------
Path = tuple[str | int, ...]


def numeric_leaves(doc: Any, at: Path = ()) -> list[Path]:
    """Paths of every int or float (not bool) in a JSON-like document."""
    if isinstance(doc, dict):
        return [p for k, v in doc.items() for p in numeric_leaves(v, (*at, k))]
    if isinstance(doc, list):
        return [p for i, v in enumerate(doc) for p in numeric_leaves(v, (*at, i))]
    return [at] if isinstance(doc, int | float) and not isinstance(doc, bool) else []


def replaced(doc: Any, path: Path, value: Any) -> Any:
    out = copy.deepcopy(doc)
    node = out
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return out


def value_at(message: BaseModel, path: Path) -> Any:
    node: Any = message
    for part in path:
        node = node[part] if isinstance(part, int) else getattr(node, part)
    return node


def documented_range(path: Path) -> Range:
    """The range of the field at ``path``: by its full pattern, else (points) by its tail."""
    pattern = ".".join("*" if isinstance(p, int) else p for p in path)
    for key in (pattern, *(".".join(pattern.split(".")[-n:]) for n in (2, 1))):
        if key in RANGES:
            return RANGES[key]
    raise AssertionError(f"no documented range for {pattern}")


def in_range(value: Any, r: Range) -> bool:
    low, high, open_low = r
    if not isinstance(value, int | float) or not math.isfinite(value):
        return False
    return (low < value if open_low else low <= value) and value <= high


def points_of(message: BaseModel) -> list[tuple[str, Point]]:
    return [(name, value) for name in type(message).model_fields
            if isinstance(value := getattr(message, name), Point)]


def next_step(message: BaseModel) -> None:
    """What the service does first with a decoded message; raises only its own errors."""
    for name, point in points_of(message):
        cell = cell_of_point(FINE, point, field=name)
        assert FINE.in_bounds(*cell)
    if isinstance(message, TruckState):
        FINE.cell_of_world(message.x, message.y, field="truck_state")
    if isinstance(message, RouteRequest):
        options = SITE.planner.options(alpha=message.alpha, max_expansions=message.max_expansions)
        assert options.max_expansions is None or options.max_expansions < 2**63  # int64 kernel
    if isinstance(message, TerrainUpdate):
        edit = apply_update(FINE, message)
        assert float(np.abs(edit.terrain.z).max()) <= MAX_ELEVATION_M


def check_hostile(model: type[BaseModel], doc: dict[str, Any], path: Path, value: Any) -> None:
    bad = replaced(doc, path, value)
    payloads: list[Callable[[], BaseModel]] = [
        lambda: decode(model, json.dumps(bad)),  # NaN and Infinity as JSON tokens
        lambda: model.model_validate(bad)]
    for parse in payloads:
        try:
            message = parse()
        except ValidationError as exc:
            assert to_error(exc).code == ErrorCode.BAD_REQUEST
            continue
        got = value_at(message, path)
        assert in_range(got, documented_range(path)), (
            f"{model.__name__}.{'.'.join(map(str, path))} = {value!r} accepted as {got!r}")
        try:
            next_step(message)
        except (PlannerError, DispatchError) as exc:
            assert to_error(exc).code != ErrorCode.INTERNAL, exc


# -- decoding: hostile numbers in valid messages -------------------------------------------
@pytest.mark.parametrize("model", list(MESSAGES), ids=[m.__name__ for m in MESSAGES])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_hostile_number_is_refused_or_in_its_documented_range(
        model: type[BaseModel], data: st.DataObject) -> None:
    doc = data.draw(MESSAGES[model], label="valid message")
    model.model_validate(doc)  # the strategy's messages are valid
    path = data.draw(st.sampled_from(numeric_leaves(doc)), label="field")
    check_hostile(model, doc, path, data.draw(st.sampled_from(HOSTILE), label="value"))


@pytest.mark.parametrize("model", list(MESSAGES), ids=[m.__name__ for m in MESSAGES])
def test_every_hostile_value_in_every_field_of_one_message(model: type[BaseModel]) -> None:
    """Exhaustive over fields and values for one message with every optional field."""
    bodies: dict[type[BaseModel], dict[str, Any]] = {
        RouteRequest: {"request_id": "r", "start": {"x": 1.0, "y": 2.0}, "goal": {"cell": [1, 2]},
                       "alpha": 0.5, "max_expansions": 100, "timeout_s": 1.0},
        HaulTask: {"task_id": "t", "origin": {"cell": [0, 0]}, "destination": {"x": 0, "y": 0},
                   "payload_t": 220.0, "priority": 5},
        TruckState: {"truck_id": "truck-1", "x": 1.0, "y": 1.0, "z": 3.0, "speed_mps": 8.0,
                     "payload_t": 220.0, "revision": 2, "progress": 0.5},
        TripReport: {"truck_id": "truck-1", "route_id": "t.haul", "revision": 1, "loaded": True,
                     "planned_eta_s": 60.0, "travel_time_s": 61.0, "length_m": 500.0},
        TaskStatus: {"task_id": "t", "status": "planned", "eta_s": 100.0},
        TerrainUpdate: {"update_id": "u", "ops": [
            {"op": "set_z", "region": {"rect": [0, 0, 1, 1]}, "z_m": 2.0},
            {"op": "add_z", "region": {"polygon": [[0, 0], [3, 0], [0, 2]]}, "z_m": -1.0}]},
    }
    doc = {"schema_version": 1, **bodies[model],
           "header": {"sender": "s", "seq": 3, "stamp": "2026-01-01T00:00:00Z"}}
    model.model_validate(doc)
    for path in numeric_leaves(doc):
        for value in HOSTILE:
            check_hostile(model, doc, path, value)


@pytest.mark.parametrize("stamp", [
    "0001-01-01T00:00:00+23:59", "9999-12-31T23:59:59-23:59", "0001-01-01T00:00:00+00:00",
    "9999-12-31T23:59:59Z", "10000-01-01T00:00:00Z", "2026-01-01T00:00:00"])
def test_a_stamp_out_of_range_in_utc_is_a_validation_error(stamp: str) -> None:
    doc = {"sender": "s", "seq": 0, "stamp": stamp}
    try:
        header = decode(Header, json.dumps(doc))
    except ValidationError as exc:
        assert to_error(exc).code == ErrorCode.BAD_REQUEST
    else:
        offset = header.stamp.utcoffset()
        assert offset is not None and offset.total_seconds() == 0


def test_off_the_grid_but_in_range_is_still_out_of_bounds_not_bad_request() -> None:
    """The bounds refuse garbage only: a point just off the site stays ``out_of_bounds``."""
    req = decode(RouteRequest, json.dumps({"request_id": "r", "start": {"x": -MAX_WORLD_M, "y": 0},
                                           "goal": {"cell": [MAX_CELL_INDEX, 0]}}))
    for name, point in points_of(req):
        with pytest.raises(PlannerError) as info:
            cell_of_point(SITE.terrain, point, field=name)
        assert to_error(info.value).code == ErrorCode.OUT_OF_BOUNDS


def test_an_update_that_would_lift_a_cell_past_the_elevation_bound_is_a_bad_request() -> None:
    for ops in ([{"op": "set_z", "region": {"rect": [0, 0, 0, 0]}, "z_m": 1e308}],
                [{"op": "set_z", "region": {"rect": [0, 0, 0, 0]}, "z_m": MAX_ELEVATION_M},
                 {"op": "add_z", "region": {"rect": [0, 0, 1, 0]}, "z_m": 1.0}]):
        update = decode(TerrainUpdate, json.dumps({"update_id": "u", "ops": ops}))
        with pytest.raises(DispatchError) as info:
            apply_update(FINE, update)
        err = to_error(info.value)
        assert err.code == ErrorCode.BAD_REQUEST and err.field == f"ops.{len(ops) - 1}.z_m"
    at_bound = decode(TerrainUpdate, json.dumps({"update_id": "u", "ops": [
        {"op": "set_z", "region": {"rect": [0, 0, 0, 0]}, "z_m": -MAX_ELEVATION_M}]}))
    assert apply_update(FINE, at_bound).terrain.z[0, 0] == -MAX_ELEVATION_M


# -- end to end: a real dispatcher on the in-memory bus ----------------------------------------
class Service:
    """A Dispatcher on the demo site over an InMemoryBus, and a client session that sees every
    task status."""

    def __init__(self) -> None:
        self.bus = InMemoryBus()
        self.client = self.bus.connect()
        self.pool = ThreadPool(SITE.terrain, workers=1)
        self.metrics = DispatcherMetrics("d1", process_metrics=False)
        self.dispatcher = Dispatcher(site=SITE, bus=self.bus, pool=self.pool, keys=KEYS,
                                     dispatcher_id="d1", cache=RouteCache(100),
                                     metrics=self.metrics)
        self._cv = threading.Condition()
        self.statuses: dict[str, list[TaskStatus]] = {}
        self._sub = self.client.subscribe(KEYS.task_status_all(), self._on_status)
        self.dispatcher.start()

    def _on_status(self, key: str, payload: bytes) -> None:
        status = decode(TaskStatus, payload)
        with self._cv:
            self.statuses.setdefault(status.task_id, []).append(status)
            self._cv.notify_all()

    def plan(self, payload: bytes) -> Error:
        replies = self.client.get(KEYS.plan(), payload, timeout_s=TIMEOUT)
        assert len(replies) == 1 and not replies[0].ok, replies
        return decode(Error, replies[0].payload)

    def put(self, key: str, payload: bytes) -> None:
        self.client.put(key, payload)

    def wait_failed(self, task_id: str) -> Error:
        """The error of the task's ``failed`` status, once it has come."""
        def failed() -> Error | None:
            return next((s.error for s in self.statuses.get(task_id, ()) if s.error), None)

        with self._cv:
            assert self._cv.wait_for(failed, TIMEOUT), (
                f"no failed status of task {task_id} within {TIMEOUT} s (seen "
                f"{[s.status for s in self.statuses.get(task_id, ())]})")
            error = failed()
        assert error is not None
        return error

    def errors(self, code: ErrorCode) -> float:
        """``pitdispatch_errors_total{code=...}``, read from the dispatcher's own registry."""
        value = self.metrics.registry.get_sample_value(
            "pitdispatch_errors_total", {"dispatcher": "d1", "code": code.value})
        assert value is not None
        return value

    def close(self) -> None:
        self.dispatcher.stop()
        self._sub.close()
        self.client.close()
        self.bus.close()
        self.pool.close()


@pytest.fixture
def service() -> Iterator[Service]:
    s = Service()
    yield s
    s.close()


def _json(doc: Any) -> bytes:
    return json.dumps(doc).encode()


def _header(seq: Any = 1, stamp: str = "2026-01-01T00:00:00Z") -> dict[str, Any]:
    return {"sender": "truck-1", "seq": seq, "stamp": stamp}


_PLAN = {"request_id": "r1", "start": {"location": "park"}, "goal": {"location": "crusher"}}
HOSTILE_PLANS: list[dict[str, Any]] = [
    *({**_PLAN, "start": {"x": v, "y": 10.0}} for v in (1e308, -1e308, math.nan, math.inf)),
    *({**_PLAN, "goal": {"cell": c}} for c in ([2**63, 0], [0, -(2**63)], [10**100, 1],
                                               [1e308, 0], [math.nan, 0])),
    *({**_PLAN, "max_expansions": v} for v in (2**63, 10**100, -1, 0, math.inf)),
    *({**_PLAN, "timeout_s": v} for v in (math.nan, math.inf, -1, 0, 1e308)),
    *({**_PLAN, "alpha": v} for v in (math.nan, -math.inf, -1, 1e308)),
    {**_PLAN, "header": _header(2**63)},
    {**_PLAN, "header": _header(1, "0001-01-01T00:00:00+23:59")},
]
_TASK = {"origin": {"location": "shovel-1"}, "destination": {"location": "crusher"}}
HOSTILE_TASKS: list[dict[str, Any]] = [
    *({**_TASK, "payload_t": v} for v in (math.nan, math.inf, -1, 1e308)),
    *({**_TASK, "priority": v} for v in (2**63, -1, 1e308)),
    {**_TASK, "origin": {"cell": [2**63, 0]}},
    {**_TASK, "origin": {"cell": [-(10**100), 0]}},
    {**_TASK, "destination": {"x": 1e308, "y": 0.0}},
    {**_TASK, "destination": {"x": 0.0, "y": -math.inf}},
    {**_TASK, "header": _header(-1)},
    {**_TASK, "header": _header(1, "9999-12-31T23:59:59-23:59")},
]
_STATE = {"header": _header(), "truck_id": "truck-1", "x": 400.0, "y": 400.0}
HOSTILE_STATES: list[dict[str, Any]] = [
    *({**_STATE, "x": v} for v in (1e308, -1e308, math.nan)),
    {**_STATE, "z": 1e308}, {**_STATE, "speed_mps": -1}, {**_STATE, "speed_mps": 1e308},
    {**_STATE, "payload_t": math.inf}, {**_STATE, "revision": 2**63},
    {**_STATE, "revision": 0}, {**_STATE, "progress": math.nan},
    {**_STATE, "header": _header(10**100)},
    {**_STATE, "header": _header(1, "0001-01-01T00:00:00+23:59")},
]
_TRIP = {"header": _header(), "truck_id": "truck-1", "route_id": "t.haul", "revision": 1,
         "loaded": True, "planned_eta_s": 60.0, "travel_time_s": 60.0, "length_m": 500.0}
HOSTILE_TRIPS: list[dict[str, Any]] = [
    {**_TRIP, "revision": 2**63}, {**_TRIP, "revision": 0}, {**_TRIP, "planned_eta_s": math.inf},
    {**_TRIP, "travel_time_s": -1}, {**_TRIP, "length_m": 1e308},
]
HOSTILE_UPDATES: list[dict[str, Any]] = [
    {"update_id": "u1", "ops": [{"op": "set_z", "region": {"rect": [0, 0, 1, 1]}, "z_m": z}]}
    for z in (1e308, -1e308, math.nan, math.inf)] + [
    {"update_id": "u2", "ops": [{"op": "block", "region": {"rect": [0, 0, 2**63, 1]}}]},
    {"update_id": "u3", "ops": [{"op": "block", "region": {"rect": [-(10**100), 0, 1, 1]}}]},
    {"update_id": "u4", "ops": [{"op": "block", "region": {
        "polygon": [[0, 0], [1e308, 0], [0, 1e308]]}}]},
    {"update_id": "u5", "ops": [{"op": "unblock", "region": {
        "polygon": [[0, 0], [math.inf, 0], [0, 3]]}}]},
]
HOSTILE_STATUSES: list[dict[str, Any]] = [
    {"header": {**_header(), "sender": "d9"}, "task_id": "other", "status": "planned",
     "eta_s": v} for v in (math.inf, -1, 1e308)]


def test_hostile_numbers_through_the_service_are_bad_request_and_never_internal(
        service: Service) -> None:
    for doc in HOSTILE_PLANS:
        err = service.plan(_json(doc))
        assert err.code == ErrorCode.BAD_REQUEST, (doc, err)
    for i, doc in enumerate(HOSTILE_TASKS):
        service.put(KEYS.task(f"t{i}"), _json({**doc, "task_id": f"t{i}"}))
    for doc in HOSTILE_STATES:
        service.put(KEYS.truck_state("truck-1"), _json(doc))
    for doc in HOSTILE_TRIPS:
        service.put(KEYS.truck_trip("truck-1"), _json(doc))
    for doc in HOSTILE_UPDATES:
        service.put(KEYS.terrain_updates(), _json(doc))
    for doc in HOSTILE_STATUSES:  # another dispatcher's, as it seems: ignored, not refused
        service.put(KEYS.task_status("other"), _json(doc))
    last = f"t{len(HOSTILE_TASKS)}"  # sent last: once its status is in, all before is handled
    service.put(KEYS.task(last), _json({**_TASK, "task_id": last, "payload_t": -1}))
    for i in range(len(HOSTILE_TASKS) + 1):
        error = service.wait_failed(f"t{i}")
        assert error.code == ErrorCode.BAD_REQUEST, (f"t{i}", error)
    counted = (len(HOSTILE_PLANS) + len(HOSTILE_TASKS) + 1 + len(HOSTILE_STATES)
               + len(HOSTILE_TRIPS) + len(HOSTILE_UPDATES))
    deadline = time.monotonic() + 30.0  # terrain updates are counted on their own thread
    while service.errors(ErrorCode.BAD_REQUEST) < counted and time.monotonic() < deadline:
        time.sleep(0.02)
    assert service.errors(ErrorCode.INTERNAL) == 0
    assert service.errors(ErrorCode.BAD_REQUEST) == counted
    assert service.dispatcher.terrains.current.version == SITE.terrain.version  # none applied


def test_numbers_in_range_but_off_the_site_are_out_of_bounds_not_internal(
        service: Service) -> None:
    for point in ({"x": -MAX_WORLD_M, "y": 0.0}, {"x": 0.0, "y": MAX_WORLD_M},
                  {"cell": [MAX_CELL_INDEX, 0]}, {"cell": [-1, 5]}):
        err = service.plan(_json({**_PLAN, "goal": point}))
        assert err.code == ErrorCode.OUT_OF_BOUNDS and err.field == "goal", err
    service.put(KEYS.truck_state("truck-1"), _json({**_STATE, "x": MAX_WORLD_M}))
    service.put(KEYS.terrain_updates(), _json({"update_id": "u", "ops": [
        {"op": "block", "region": {"rect": [MAX_CELL_INDEX - 1, 0, MAX_CELL_INDEX, 1]}}]}))
    service.put(KEYS.task("t1"), _json({**_TASK, "task_id": "t1",
                                        "origin": {"cell": [0, -MAX_CELL_INDEX]}}))
    error = service.wait_failed("t1")  # accepted first: its points are checked once taken
    assert error.code == ErrorCode.OUT_OF_BOUNDS and error.field == "origin", error
    deadline = time.monotonic() + 30.0  # the terrain update is counted on its own thread
    while service.errors(ErrorCode.OUT_OF_BOUNDS) < 4 + 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert service.errors(ErrorCode.INTERNAL) == 0
    assert service.errors(ErrorCode.OUT_OF_BOUNDS) == 4 + 3
