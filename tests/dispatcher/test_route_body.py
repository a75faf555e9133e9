"""A route reply built from parts is the Route pydantic would encode, byte for byte.

The oracle is ``encode(Route(...))`` (pydantic) for real plans on the demo
site, and ``decode(Route, ...)`` of what :func:`route_reply` builds.
"""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
from pydantic import ValidationError

from dispatcher.protocol import Header, Route, decode, encode
from dispatcher.protocol.route_body import RouteReader, planned_part, route_json, stamp_json
from dispatcher.site import builtin_site
from planner import PlanResult, plan

SITE = builtin_site("demo")
PAIRS = [("park", "crusher"), ("shovel-1", "dump-1"), ("crusher", "crusher")]


def pydantic_route(r: PlanResult, *, sender: str, seq: int, stamp: datetime, request_id: str,
                   version: str, hit: bool) -> Route:
    return Route(header=Header(sender=sender, seq=seq, stamp=stamp), route_id=f"rq-{request_id}",
                 revision=1, request_id=request_id, terrain_version=version,
                 algorithm=r.algorithm, profile=r.profile, optimal=r.optimal,
                 waypoints=r.waypoints, length_m=r.length_m, cost=r.cost, eta_s=r.planned_eta_s,
                 cruise_eta_s=r.cruise_eta_s,
                 max_grade_pct=r.max_grade_pct, nodes_expanded=r.nodes_expanded,
                 plan_ms=r.plan_ms, speed_limits_mps=r.speed_limits_mps, cache_hit=hit)


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("hit", [True, False])
@pytest.mark.parametrize("stamp", [datetime(2026, 12, 14, 19, 1, 6, 123456, tzinfo=UTC),
                                   datetime(2026, 1, 2, tzinfo=UTC),
                                   datetime(2026, 6, 1, 12, tzinfo=timezone(timedelta(hours=2)))])
def test_route_reply_is_the_pydantic_encoding(pair: tuple[str, str], hit: bool,
                                              stamp: datetime) -> None:
    t = SITE.terrain
    r = plan(t, t.locations[pair[0]], t.locations[pair[1]], SITE.profile("loaded"),
             SITE.planner.options())
    body = route_json(sender="d-1.a", seq=42, stamp=stamp, route_id="rq-req_7:x", revision=1,
                      request_id="req_7:x", terrain_version=t.version, planned=planned_part(r),
                      cache_hit=hit)
    want = pydantic_route(r, sender="d-1.a", seq=42, stamp=stamp, request_id="req_7:x",
                          version=t.version, hit=hit)
    assert body == encode(want)
    assert decode(Route, body) == want


@pytest.mark.parametrize("leg", ["to_origin", "haul"])
@pytest.mark.parametrize("revision", [1, 3])
def test_a_task_leg_is_the_pydantic_encoding(leg: str, revision: int) -> None:
    t = SITE.terrain
    r = plan(t, t.locations["shovel-1"], t.locations["crusher"], SITE.profile("loaded"),
             SITE.planner.options())
    stamp = datetime(2026, 12, 14, 19, 1, 6, 5, tzinfo=UTC)
    body = route_json(sender="d1", seq=3, stamp=stamp, route_id=f"t-9.{leg}", revision=revision,
                      task_id="t-9", truck_id="truck-2", leg=leg, terrain_version=t.version,
                      planned=planned_part(r), cache_hit=False)
    want = Route(header=Header(sender="d1", seq=3, stamp=stamp), route_id=f"t-9.{leg}",
                 revision=revision, task_id="t-9", truck_id="truck-2", leg=leg,  # type: ignore[arg-type]
                 terrain_version=t.version, algorithm=r.algorithm, profile=r.profile,
                 optimal=r.optimal, waypoints=r.waypoints, length_m=r.length_m, cost=r.cost,
                 eta_s=r.planned_eta_s, cruise_eta_s=r.cruise_eta_s, max_grade_pct=r.max_grade_pct,
                 nodes_expanded=r.nodes_expanded,
                 plan_ms=r.plan_ms, speed_limits_mps=r.speed_limits_mps)
    assert body == encode(want)
    assert decode(Route, body) == want


def test_stamp_json_is_utc_with_z() -> None:
    stamp = datetime(2026, 6, 1, 12, 0, 0, 5, tzinfo=timezone(timedelta(hours=-3)))
    assert stamp_json(stamp) == "2026-06-01T15:00:00.000005Z"
    assert f'"{stamp_json(stamp)}"'.encode() in encode(Header(sender="s", seq=0, stamp=stamp))


def test_planned_part_refuses_what_json_cannot_carry() -> None:
    t = SITE.terrain
    r = plan(t, t.locations["park"], t.locations["crusher"], SITE.profile("loaded"),
             SITE.planner.options())
    with pytest.raises(ValueError, match="waypoint"):
        planned_part(replace(r, points=np.array([[0.0, float("nan"), 1.0]])))
    with pytest.raises(ValueError, match="eta_s"):
        planned_part(replace(r, eta_s=float("inf")))
    with pytest.raises(ValueError, match="at least one waypoint"):
        planned_part(replace(r, points=np.empty((0, 3))))


def test_the_reader_decodes_what_pydantic_decodes() -> None:
    t = SITE.terrain
    r = plan(t, t.locations["shovel-1"], t.locations["crusher"], SITE.profile("loaded"),
             SITE.planner.options())
    reader = RouteReader(max_entries=2)
    planned = planned_part(r)
    for seq, (task, truck, revision, hit) in enumerate([
            ("t1", "truck-1", 1, False), ("t2", "truck-2", 1, False), ("t1", "truck-1", 2, True),
            ("t3", "truck-9", 5, False), ("t1", "truck-1", 1, False)]):
        body = route_json(sender="d1", seq=seq, stamp=datetime(2026, 1, 2, tzinfo=UTC),
                          route_id=f"{task}.haul", revision=revision, task_id=task,
                          truck_id=truck, leg="haul", terrain_version=t.version,
                          planned=planned, cache_hit=hit)
        assert reader.decode(body) == decode(Route, body)
    # another encoder's field order: decoded in full, the same
    other = encode(decode(Route, body)).replace(b'"schema_version":1,', b"")[:-1] \
        + b',"schema_version":1}'
    assert reader.decode(other) == decode(Route, other)


def test_the_reader_on_a_bad_head_of_a_known_route_does_what_pydantic_does() -> None:
    t = SITE.terrain
    r = plan(t, t.locations["park"], t.locations["crusher"], SITE.profile("loaded"),
             SITE.planner.options())
    reader = RouteReader()
    good = route_json(sender="d1", seq=1, stamp=datetime(2026, 1, 2, tzinfo=UTC),
                      route_id="t1.haul", revision=1, task_id="t1", leg="haul",
                      terrain_version=t.version, planned=planned_part(r), cache_hit=False)
    reader.decode(good)
    for bad in (good.replace(b'"revision":1', b'"revision":0'),
                good.replace(b'"task_id":"t1"', b'"task_id":"t 1"')):
        with pytest.raises(ValidationError):
            decode(Route, bad)  # the oracle refuses it
        with pytest.raises(ValidationError):
            reader.decode(bad)
    # a key repeated from the tail: pydantic keeps the last one, and so does the reader
    odd = good.replace(b'"leg":"haul"', b'"leg":"haul","waypoints":[]')
    assert reader.decode(odd) == decode(Route, odd)


def test_a_drivable_route_with_limits_and_tight_turns_is_the_pydantic_encoding() -> None:
    """The fields of a drivable route (limits per step, tightest turn, tight turns)."""
    from planner.drivable import TightTurn as PlannerTurn

    t = SITE.terrain
    r = plan(t, t.locations["shovel-1"], t.locations["crusher"], SITE.profile("loaded"),
             SITE.planner.options())
    n = len(r.points)
    limits = np.full(n - 1, 8.5)
    limits[::3] = np.inf
    r = replace(r, drivable=True, search_cost=r.cost * 1.01, speed_limits=limits,
                min_turn_radius_m=15.25, tight_turns=(PlannerTurn(10.0, 20.5, 9.75),))
    stamp = datetime(2026, 12, 14, 19, 1, 6, 5, tzinfo=UTC)
    body = route_json(sender="d1", seq=3, stamp=stamp, route_id="rq-a", revision=1,
                      request_id="a", terrain_version=t.version, planned=planned_part(r),
                      cache_hit=False)
    want = Route(header=Header(sender="d1", seq=3, stamp=stamp), route_id="rq-a", revision=1,
                 request_id="a", terrain_version=t.version, algorithm=r.algorithm,
                 profile=r.profile, optimal=r.optimal, waypoints=r.waypoints,
                 length_m=r.length_m, cost=r.cost, eta_s=r.planned_eta_s,
                 cruise_eta_s=r.cruise_eta_s, max_grade_pct=r.max_grade_pct,
                 nodes_expanded=r.nodes_expanded, plan_ms=r.plan_ms, drivable=True,
                 search_cost=r.cost * 1.01,
                 speed_limits_mps=tuple(None if v == np.inf else v for v in limits.tolist()),
                 min_turn_radius_m=15.25,
                 tight_turns=({"x": 10.0, "y": 20.5, "radius_m": 9.75},))  # type: ignore[arg-type]
    assert body == encode(want)
    decoded = decode(Route, body)
    assert decoded == want
    assert planned_part(decoded) == planned_part(r)  # a decoded route encodes the same again
    with pytest.raises(ValueError, match="speed limits"):
        planned_part(replace(r, speed_limits=limits[:-1]))
    with pytest.raises(ValidationError, match="speed_limits_mps"):
        Route.model_validate({**want.model_dump(), "speed_limits_mps": [1.0]})
