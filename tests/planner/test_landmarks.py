"""Landmark A* (ALT) against the exact algorithm: the same optimum on synthetic pits and
random obstacle terrains, never more expansions, a consistent heuristic on every edge, and
the same refusals as plan()."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import PlanOptions, Terrain, VehicleProfile, plan
from planner.errors import (
    BudgetExceeded,
    GoalBlocked,
    InvalidOptions,
    OutOfBounds,
    StartBlocked,
    UnknownLocation,
    Unreachable,
)
from planner.fields import DistanceField, build_field
from planner.graph import move_graph
from planner.landmarks import (
    build_landmarks,
    landmark_heuristic,
    pick_landmarks,
    plan_with_landmarks,
)
from planner.search import path_metrics
from planner.synthetic import build_open_pit

PROFILE = VehicleProfile()
EXACT = PlanOptions(algorithm="exact")


def random_terrain(seed: int, shape: tuple[int, int] = (36, 45), rough: float = 0.3) -> Terrain:
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(0.0, rough, size=shape), axis=1)  # ridges steeper than the limit
    blocked = rng.random(shape) < 0.15
    return Terrain(z, blocked=blocked, cell_x=3.0, cell_y=4.0)


def main_component_cells(t: Terrain, profile: VehicleProfile,
                         connectivity: int = 8) -> list[tuple[int, int]]:
    g = move_graph(t, profile.grade_limit, connectivity)
    comp = g.component.reshape(g.rows + 2, g.cols + 2)[1:-1, 1:-1]
    main = np.bincount(comp[comp >= 0]).argmax()
    return [(int(c), int(r)) for r, c in np.argwhere(comp == main)]


def check_against_exact(t: Terrain, fields: list[DistanceField], profile: VehicleProfile,
                        pairs: list[tuple[tuple[int, int], tuple[int, int]]],
                        connectivity: int = 8, active: int = 4) -> tuple[int, int]:
    opts = PlanOptions(algorithm="exact", connectivity=connectivity)
    total_lm = total_exact = 0
    for a, b in pairs:
        exact = plan(t, a, b, profile, opts)
        r = plan_with_landmarks(t, a, b, fields, profile, connectivity=connectivity,
                                active=active)
        assert r.cost == pytest.approx(exact.cost, rel=1e-9, abs=1e-12), (a, b)
        assert r.cells[0] == a and r.cells[-1] == b
        cells = np.asarray(r.cells)
        steps = np.abs(np.diff(cells, axis=0))
        assert steps.max(initial=0) <= 1 and (steps.sum(axis=1) > 0).all()
        if connectivity == 4:
            assert (steps.sum(axis=1) <= 1).all()
        assert not t.blocked[cells[:, 1], cells[:, 0]].any()
        length, cost, eta, grade = path_metrics(t, cells, profile)
        assert cost == pytest.approx(r.cost, rel=1e-9, abs=1e-12)
        assert (length, eta, grade) == (r.length_m, r.eta_s, r.max_grade_pct)
        assert grade <= profile.grade_limit * 100 + 1e-9
        assert r.nodes_expanded <= exact.nodes_expanded, (a, b)
        assert (r.algorithm, r.optimal, r.heuristic, r.method) == (
            "exact", True, "landmarks", "landmarks")
        assert r.optimal_cost == r.cost and r.gap_pct == 0.0
        total_lm += r.nodes_expanded
        total_exact += exact.nodes_expanded
    return total_lm, total_exact


def random_pairs(cells: list[tuple[int, int]], n: int,
                 seed: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(cells), size=(n, 2))
    return [(cells[i], cells[j]) for i, j in idx]


@pytest.mark.parametrize(("n", "cell", "seed"), [(40, 4.0, 1), (60, 4.0, 2), (80, 2.0, 3)])
def test_pit_routes_between_random_cells_are_exact_with_the_places_as_landmarks(
        n: int, cell: float, seed: int) -> None:
    t = build_open_pit(n, cell, seed=seed).terrain
    fields = [build_field(t, name, PROFILE) for name in sorted(t.locations)]
    pairs = random_pairs(main_component_cells(t, PROFILE), 40, seed)
    pairs += [(t.locations["shovel-1"], t.locations["park"]), ((0, 0), (n - 1, n - 1))]
    lm, ex = check_against_exact(t, fields, PROFILE, pairs)
    assert lm < ex  # the landmarks must help, not only agree


@pytest.mark.parametrize("seed", [4, 5, 6])
@pytest.mark.parametrize("connectivity", [4, 8])
def test_random_obstacle_terrains_with_picked_landmarks(seed: int, connectivity: int) -> None:
    t = random_terrain(seed)
    profile = VehicleProfile(grade_limit=0.12)
    fields = build_landmarks(t, profile, 4, connectivity=connectivity)
    assert len(fields) == 4 and len({f.source for f in fields}) == 4
    cells = main_component_cells(t, profile, connectivity)
    assert all(f.source in cells for f in fields)
    check_against_exact(t, fields, profile, random_pairs(cells, 40, seed),
                        connectivity=connectivity, active=2)


def test_the_empty_truck_and_a_single_landmark_give_the_same_optimum() -> None:
    t = build_open_pit(50, 4.0, seed=7).terrain
    empty = PROFILE.empty()  # same grade limit and rolling resistance: the fields serve it
    fields = [build_field(t, "crusher", PROFILE)]
    pairs = random_pairs(main_component_cells(t, empty), 20, 7)
    check_against_exact(t, fields, empty, pairs, active=1)
    check_against_exact(t, [], empty, pairs[:5])  # no landmark: exact's own heuristic


@pytest.mark.parametrize("seed", [8, 9])
@pytest.mark.parametrize("kind", ["pit", "random"])
def test_the_heuristic_is_consistent_on_every_edge_and_admissible(seed: int, kind: str) -> None:
    if kind == "pit":
        t, profile = build_open_pit(50, 4.0, seed=seed).terrain, PROFILE
    else:
        t, profile = random_terrain(seed, rough=0.15), VehicleProfile(grade_limit=0.12)
    cells = main_component_cells(t, profile)
    rng = np.random.default_rng(seed)
    fields = [build_field(t, cells[i], profile) for i in rng.choice(len(cells), 3)]
    g = move_graph(t, profile.grade_limit, 8)
    z = g.z
    for goal in (cells[i] for i in rng.choice(len(cells), 3)):
        h = np.pad(landmark_heuristic(t, goal, fields, profile), 1,
                   constant_values=np.inf).ravel()
        truth = build_field(t, goal, profile).cost
        reach = np.isfinite(truth)
        assert (h[reach] <= truth[reach] * (1 + 1e-12) + 1e-9).all()  # admissible
        assert h[g.index(*goal)] == 0.0
        checked = 0
        for k in range(8):
            u = np.flatnonzero((g.moves >> k) & 1)
            u = u[reach[u]]
            v = u + g.offsets[k]
            L = g.step_xy[k]
            dz = z[v] - z[u]
            c = np.sqrt(L * L + dz * dz) * (1.0 + np.abs(dz) / L / profile.rolling_resistance)
            assert (h[u] <= c + h[v] + 1e-9).all(), k  # consistent
            checked += u.size
        assert checked > 1000
    # the active set of a query is a subset of the fields: still consistent, never above
    part = landmark_heuristic(t, cells[0], fields, profile, start=cells[-1], active=1)
    full = landmark_heuristic(t, cells[0], fields, profile)
    assert (part <= full).all()


def test_start_equal_to_goal_and_location_names() -> None:
    t = build_open_pit(40, 4.0, seed=1).terrain
    fields = [build_field(t, "park", PROFILE)]
    r = plan_with_landmarks(t, "crusher", "crusher", fields)
    assert r.cells == (t.locations["crusher"],) and r.cost == 0.0 and r.nodes_expanded == 0
    r = plan_with_landmarks(t, "shovel-1", "dump-1", fields)
    assert r.cost == pytest.approx(plan(t, "shovel-1", "dump-1", options=EXACT).cost, rel=1e-9)


def test_refusals_match_plan() -> None:
    z = np.zeros((6, 9))
    blocked = np.zeros((6, 9), bool)
    blocked[:, 4] = True  # a wall: the right side cannot be reached from the left
    t = Terrain(z, blocked=blocked, locations={"a": (0, 0)})
    fields = [build_field(t, (0, 5), PROFILE)]
    with pytest.raises(Unreachable):
        plan_with_landmarks(t, (0, 0), (8, 5), fields)
    with pytest.raises(StartBlocked):
        plan_with_landmarks(t, (4, 2), (0, 5), fields)
    with pytest.raises(GoalBlocked):
        plan_with_landmarks(t, (0, 0), (4, 2), fields)
    with pytest.raises(UnknownLocation):
        plan_with_landmarks(t, "nowhere", (0, 5), fields)
    with pytest.raises(OutOfBounds):
        plan_with_landmarks(t, (0, 0), (9, 0), fields)
    other = Terrain(z + 1.0, blocked=blocked)
    with pytest.raises(InvalidOptions, match="built on terrain"):
        plan_with_landmarks(other, (0, 0), (0, 5), fields)
    with pytest.raises(InvalidOptions, match="grade limit"):
        plan_with_landmarks(t, (0, 0), (0, 5), fields, VehicleProfile(grade_limit=0.1))
    with pytest.raises(InvalidOptions, match="rolling resistance"):
        plan_with_landmarks(t, (0, 0), (0, 5), fields, VehicleProfile(rolling_resistance=0.02))
    with pytest.raises(InvalidOptions, match="moves"):
        plan_with_landmarks(t, (0, 0), (0, 5), fields, connectivity=4)
    for bad in ({"active": 0}, {"active": True}, {"max_expansions": 0},
                {"max_time_s": -1.0}, {"connectivity": 6}):
        with pytest.raises(InvalidOptions):
            plan_with_landmarks(t, (0, 0), (0, 5), fields, **bad)  # type: ignore[arg-type]
    # a field that cannot reach the endpoints is skipped, not trusted
    right = [build_field(t, (8, 0), PROFILE)]
    r = plan_with_landmarks(t, (0, 0), (3, 5), right)
    assert r.cost == pytest.approx(plan(t, (0, 0), (3, 5), options=EXACT).cost, rel=1e-12)


def test_budgets() -> None:
    t = build_open_pit(60, 4.0, seed=2).terrain
    fields = [build_field(t, "park", PROFILE)]
    a, b = t.locations["shovel-1"], t.locations["dump-1"]
    with pytest.raises(BudgetExceeded) as info:
        plan_with_landmarks(t, a, b, fields, max_expansions=5)
    assert info.value.reason == "expansions" and info.value.nodes_expanded == 5
    with pytest.raises(BudgetExceeded) as info:
        plan_with_landmarks(t, a, b, fields, max_time_s=1e-9)
    assert info.value.reason == "time"
    r = plan_with_landmarks(t, a, b, fields, max_expansions=10**6, max_time_s=60.0)
    assert r.optimal


def test_picking_spreads_landmarks_and_keeps_to_the_largest_component() -> None:
    z = np.zeros((20, 30))
    blocked = np.zeros((20, 30), bool)
    blocked[:, 10] = True  # a small left part, a large right part
    t = Terrain(z, blocked=blocked)
    cells = pick_landmarks(t, PROFILE, 3)
    assert len(cells) == 3 and all(c[0] > 10 for c in cells)
    assert cells[0] == (29, 0)  # the free cell of the large part nearest a corner
    assert cells[1] == (11, 19)  # then the farthest from it
    by_cost = pick_landmarks(t, PROFILE, 2, by="cost")
    assert by_cost[0] == (29, 0) and by_cost[1] in {(11, 19)}
    seeded = build_landmarks(t, PROFILE, 2, seed_points=[(20, 10)])
    assert seeded[0].source == (20, 10) and len(seeded) == 3
    assert {f.source for f in seeded[1:]} <= {(11, 0), (11, 19), (29, 0), (29, 19)}
    kept = build_landmarks(t, PROFILE, 1, seed_fields=seeded)
    assert len(kept) == 1 and kept[0].source not in {f.source for f in seeded}
    assert build_landmarks(t, PROFILE, 0) == []
    with pytest.raises(InvalidOptions):
        build_landmarks(t, PROFILE, -1)
    with pytest.raises(InvalidOptions, match="by"):
        build_landmarks(t, PROFILE, 1, by="random")  # type: ignore[arg-type]
    with pytest.raises(InvalidOptions, match="grade limit"):
        build_landmarks(t, VehicleProfile(grade_limit=0.1), 1, seed_fields=seeded)
    tiny = Terrain(np.zeros((1, 2)))
    assert len(build_landmarks(tiny, PROFILE, 5)) == 2  # every reachable cell taken
    assert math.isfinite(build_landmarks(tiny, PROFILE, 1)[0].cost.min())
