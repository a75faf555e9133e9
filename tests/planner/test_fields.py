"""Distance fields against two oracles: networkx Dijkstra over the exported move graph (the
whole field, every cell) and the planner's exact A* (every pair of the demo site's places,
both profiles), plus the read-out route's own legality and cost."""

from __future__ import annotations

import math
import threading

import networkx as nx
import numpy as np
import pytest

from dispatcher.site import builtin_site
from planner import PlanOptions, Terrain, Unreachable, VehicleProfile, plan
from planner.answer import answer
from planner.errors import GoalBlocked, InvalidOptions, StartBlocked
from planner.export import to_networkx
from planner.fields import (
    DistanceField,
    FieldSet,
    build_field,
    build_fields,
    field_bytes,
    fields_of,
    route_from_field,
)
from planner.search import path_metrics

SITE = builtin_site("demo", roads=False)  # no speed caps: loaded and empty share fields


def random_terrain(seed: int, shape: tuple[int, int] = (24, 31)) -> Terrain:
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(0.0, 0.35, size=shape), axis=1)  # ridges steeper than the limit
    blocked = rng.random(shape) < 0.12
    return Terrain(z, blocked=blocked, cell_x=3.0, cell_y=4.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("connectivity", [4, 8])
def test_a_field_is_dijkstra_from_its_source_at_every_cell(seed: int, connectivity: int) -> None:
    t = random_terrain(seed)
    profile = VehicleProfile(grade_limit=0.12)
    free = [(int(c), int(r)) for r, c in np.argwhere(~t.blocked)]
    source = free[len(free) // 2]
    f = build_field(t, source, profile, connectivity=connectivity)
    dist = nx.single_source_dijkstra_path_length(to_networkx(t, profile, connectivity),
                                                 source, weight="weight")
    for cell in free:
        want = dist.get(cell, math.inf)
        got = f.cost_from(t, cell)
        if math.isinf(want):
            assert math.isinf(got), cell
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9), cell
    assert f.nbytes == 8 * (t.shape[0] + 2) * (t.shape[1] + 2)


@pytest.mark.parametrize("profile_name", ["loaded", "empty"])
def test_read_out_routes_are_the_exact_optimum_to_and_from_every_place(
        profile_name: str) -> None:
    t, profile = SITE.terrain, SITE.profile(profile_name)
    places = sorted(t.locations)
    for source in places:
        f = build_field(t, source, profile)
        for start in places:
            r = route_from_field(f, t, start)
            exact = plan(t, start, source, profile, PlanOptions(algorithm="exact"))
            assert r.cost == pytest.approx(exact.cost, rel=1e-9, abs=1e-12), (start, source)
            assert r.cells[0] == t.locations[start] and r.cells[-1] == t.locations[source]
            cells = np.asarray(r.cells)
            steps = np.abs(np.diff(cells, axis=0))
            assert steps.max(initial=0) <= 1 and (steps.sum(axis=1) > 0).all()
            assert not t.blocked[cells[:, 1], cells[:, 0]].any()
            _, cost, eta, grade = path_metrics(t, cells, profile)
            assert cost == pytest.approx(r.cost, rel=1e-9, abs=1e-12)
            assert (eta, grade) == (r.eta_s, r.max_grade_pct)
            assert grade <= profile.grade_limit * 100 + 1e-9
            back = plan(t, source, start, profile, PlanOptions(algorithm="exact"))
            assert back.cost == pytest.approx(r.cost, rel=1e-9, abs=1e-12)  # symmetric


def test_a_field_refuses_another_terrain_a_blocked_start_and_an_unreachable_one() -> None:
    z = np.zeros((5, 7))
    blocked = np.zeros((5, 7), bool)
    blocked[:, 3] = True  # a wall: the right side cannot be reached
    t = Terrain(z, blocked=blocked)
    f = build_field(t, (0, 0))
    assert math.isinf(f.cost_from(t, (6, 4))) and f.cost_from(t, (2, 4)) > 0
    with pytest.raises(Unreachable):
        route_from_field(f, t, (6, 4))
    with pytest.raises(StartBlocked):
        route_from_field(f, t, (3, 2))
    with pytest.raises(StartBlocked):
        build_field(t, (3, 0))
    other = Terrain(z + 1.0, blocked=blocked)
    with pytest.raises(InvalidOptions, match="built on terrain"):
        route_from_field(f, other, (1, 1))
    assert route_from_field(f, t, (0, 0)).cells == ((0, 0),)


# -- reading a route out the other way, field sets, building many, answer() ----------------
def test_a_reversed_read_out_runs_from_the_source_with_its_own_eta() -> None:
    t, loaded, empty = SITE.terrain, SITE.profile("loaded"), SITE.profile("empty")
    f = build_field(t, "crusher", loaded)
    for start in ("shovel-1", "park"):
        there = route_from_field(f, t, start, empty)
        back = route_from_field(f, t, start, empty, reverse=True)
        assert back.cells == tuple(reversed(there.cells))
        assert back.cost == pytest.approx(there.cost, rel=1e-12)
        exact = plan(t, "crusher", start, empty, PlanOptions(algorithm="exact"))
        assert back.cost == pytest.approx(exact.cost, rel=1e-9)
        _, _, eta, _ = path_metrics(t, np.asarray(back.cells), empty)
        assert back.eta_s == eta and back.profile == "empty"  # the empty truck's speeds
        assert back.method == "field" and back.optimal_cost == back.cost
    steeper = VehicleProfile(grade_limit=0.1)
    with pytest.raises(InvalidOptions, match="grade limit"):
        route_from_field(f, t, "park", steeper)


def test_build_fields_shares_one_field_between_profiles_of_one_cost_and_keeps_the_cap() -> None:
    t = SITE.terrain
    places = sorted(t.locations)
    fs = FieldSet(t.version)
    other = VehicleProfile(grade_limit=0.1)
    report = build_fields(t, places, [SITE.profile("loaded"), SITE.profile("empty"), other],
                          threads=2, into=fs)
    assert len(report.built) == len(fs) == 2 * len(places)  # loaded and empty: one field
    for name in places:
        cell = t.locations[name]
        assert fs.get(cell, SITE.profile("empty")) is fs.get(cell, SITE.profile("loaded"))
        assert fs.get(cell, other) is not None and fs.get(cell, other) is not fs.get(
            cell, SITE.profile("loaded"))
    assert fs.nbytes == report.nbytes == 2 * len(places) * field_bytes(t)
    assert len(fs.serving(other)) == len(places)
    # again: nothing new to build
    assert build_fields(t, places, [other], into=fs).built == []
    # a cap of two fields and a half: two built, the rest skipped and listed
    capped = FieldSet(t.version)
    r = build_fields(t, places, [other], max_bytes=int(2.5 * field_bytes(t)), into=capped)
    assert len(capped) == 2 and len(r.skipped) == len(places) - 2
    assert {why for _, why in r.skipped} == {"memory cap"}
    with pytest.raises(ValueError, match="added to the fields of another"):
        FieldSet("another").add(next(iter(fs)))


def test_a_stopped_build_starts_no_further_field() -> None:
    t = SITE.terrain
    stop = threading.Event()
    built: list[str] = []

    def progress(n: int, total: int, f: DistanceField) -> None:
        built.append(str(f.name))
        stop.set()

    r = build_fields(t, sorted(t.locations), [VehicleProfile()], threads=1,
                     into=FieldSet(t.version), progress=progress, stop=stop)
    assert len(built) == 1 and len(r.built) == 1
    assert len(r.skipped) == len(t.locations) - 1


def test_fields_belong_to_their_terrain_object() -> None:
    t = SITE.terrain.replace()  # the same contents, a fresh object: no fields yet
    assert len(fields_of(t)) == 0 and fields_of(t) is fields_of(t)
    closed = t.replace(blocked=np.ones_like(t.blocked))
    assert fields_of(closed) is not fields_of(t)


@pytest.mark.parametrize("algorithm", ["exact", "improved", "astar"])
def test_answer_reads_exact_routes_out_of_fields_and_prices_the_others(algorithm: str) -> None:
    t = SITE.terrain.replace()
    loaded = SITE.profile("loaded")
    build_fields(t, ["crusher", "shovel-2"], [loaded])
    options = PlanOptions(algorithm=algorithm)  # type: ignore[arg-type]
    for start, goal in [("park", "crusher"), ("crusher", "park"), ("shovel-1", "shovel-2"),
                        ("park", "dump-1")]:
        got = answer(t, start, goal, loaded, options)
        exact = plan(t, start, goal, loaded, PlanOptions(algorithm="exact"))
        covered = "crusher" in (start, goal) or "shovel-2" in (start, goal)
        assert got.cells[0] == t.locations[start] and got.cells[-1] == t.locations[goal]
        if algorithm == "exact" and covered:
            assert got.method == "field" and got.nodes_expanded == 0
            assert got.cost == pytest.approx(exact.cost, rel=1e-9)
        elif algorithm == "exact":  # the two fields are landmarks: exact, fewer expansions
            assert got.method == "landmarks" and got.optimal_cost == got.cost
            assert got.cost == pytest.approx(exact.cost, rel=1e-9)
            assert got.nodes_expanded <= exact.nodes_expanded
            continue
        else:
            searched = plan(t, start, goal, loaded, options)
            assert got.method == "search" and got.cells == searched.cells
        if covered:
            assert got.optimal_cost == pytest.approx(exact.cost, rel=1e-9)
            assert got.gap_pct == pytest.approx(
                max(0.0, (got.cost - exact.cost) / exact.cost * 100), abs=1e-7)
        else:
            assert got.optimal_cost is None and got.gap_pct is None


def test_answer_raises_what_plan_raises() -> None:
    z = np.zeros((5, 7))
    blocked = np.zeros((5, 7), bool)
    blocked[:, 3] = True
    t = Terrain(z, blocked=blocked, locations={"a": (0, 0), "far": (6, 4), "wall": (3, 1)})
    build_fields(t, ["a"], [VehicleProfile()])
    exact = PlanOptions(algorithm="exact")
    with pytest.raises(Unreachable):
        answer(t, "far", "a", options=exact)
    with pytest.raises(StartBlocked):
        answer(t, "wall", "a", options=exact)
    with pytest.raises(GoalBlocked):
        answer(t, "a", "wall", options=exact)
    with pytest.raises(ValueError, match="fields of terrain"):
        answer(t, "a", "far", fields=FieldSet("another"))
