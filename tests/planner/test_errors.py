"""Every error code ``plan()`` and its options can raise, and what the messages say."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from planner import (
    ALGORITHMS,
    BudgetExceeded,
    GoalBlocked,
    InvalidOptions,
    OutOfBounds,
    PlannerError,
    PlanOptions,
    StartBlocked,
    Terrain,
    UnknownLocation,
    Unreachable,
    plan,
)


def opts(algorithm: str = "improved", **kw: object) -> PlanOptions:
    return PlanOptions(algorithm=algorithm, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def small() -> Terrain:
    blocked = np.zeros((4, 5), bool)
    blocked[2, 3] = True  # cell (3, 2)
    return Terrain(np.zeros((4, 5)), blocked=blocked, cell_x=2.0, cell_y=2.0,
                   origin=(100.0, 200.0), locations={"shovel": (0, 0), "crusher": (4, 3)})


@functools.cache
def flat(n: int) -> Terrain:
    return Terrain(np.zeros((n, n)))


# -- bad points ---------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize(("start", "goal", "field", "named"), [
    ((5, 0), (0, 0), "start", "(5, 0)"),
    ((0, 0), (0, 4), "goal", "(0, 4)"),
    ((-1, 0), (0, 0), "start", "(-1, 0)"),
    ((0, 0), (2, -3), "goal", "(2, -3)"),
])
def test_out_of_bounds_cell(small: Terrain, algorithm: str, start: tuple[int, int],
                            goal: tuple[int, int], field: str, named: str) -> None:
    with pytest.raises(OutOfBounds) as info:
        plan(small, start, goal, options=opts(algorithm))
    assert info.value.code == "out_of_bounds"
    assert info.value.field == field
    assert named in str(info.value)
    assert "columns 0..4" in str(info.value) and "rows 0..3" in str(info.value)


def test_out_of_bounds_world_point(small: Terrain) -> None:
    # cells centred at x 100..108, y 200..206; 2 m cells, so x 109.1 rounds to column 5
    assert small.cell_of_world(108.9, 205.1) == (4, 3)
    assert small.cell_of_world(99.1, 199.1) == (0, 0)
    for x, y in [(109.1, 200.0), (100.0, 207.1), (98.9, 203.0), (104.0, 198.9)]:
        with pytest.raises(OutOfBounds) as info:
            small.cell_of_world(x, y, field="start")
        assert info.value.code == "out_of_bounds"
        assert info.value.field == "start"
        assert f"{x:g}" in str(info.value) and f"{y:g}" in str(info.value)
        assert "off the map" in str(info.value)
    with pytest.raises(OutOfBounds):
        small.cell_of_world(float("nan"), 200.0)


def test_malformed_cell(small: Terrain) -> None:
    with pytest.raises(OutOfBounds) as info:
        plan(small, (1.5, 0), (0, 0))  # type: ignore[arg-type]
    assert info.value.code == "out_of_bounds"
    with pytest.raises(OutOfBounds):
        plan(small, (1, 2, 3), (0, 0))  # type: ignore[arg-type]


def test_unknown_location(small: Terrain) -> None:
    assert plan(small, "shovel", "crusher").cells[-1] == (4, 3)
    for start, goal, field in [("nowhere", "crusher", "start"), ("shovel", "dump-9", "goal")]:
        with pytest.raises(UnknownLocation) as info:
            plan(small, start, goal)
        err = info.value
        assert err.code == "unknown_location"
        assert err.field == field
        bad = start if field == "start" else goal
        assert repr(bad) in str(err)
        assert "crusher" in str(err) and "shovel" in str(err)  # lists the known names


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_start_and_goal_blocked(small: Terrain, algorithm: str) -> None:
    with pytest.raises(StartBlocked) as info:
        plan(small, (3, 2), (0, 0), options=opts(algorithm))
    assert (info.value.code, info.value.field) == ("start_blocked", "start")
    assert "(3, 2)" in str(info.value)
    with pytest.raises(GoalBlocked) as info2:
        plan(small, (0, 0), (3, 2), options=opts(algorithm))
    assert (info2.value.code, info2.value.field) == ("goal_blocked", "goal")
    assert "(3, 2)" in str(info2.value)
    # both blocked: the start is reported first
    with pytest.raises(StartBlocked):
        plan(small, (3, 2), (3, 2), options=opts(algorithm))


# -- unreachable --------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_unreachable_is_refused_before_searching(algorithm: str) -> None:
    # goal (15, 15) walled in by a ring of blocked cells on a 30 x 30 map
    blocked = np.zeros((30, 30), bool)
    blocked[13:18, 13:18] = True
    blocked[14:17, 14:17] = False
    t = Terrain(np.zeros((30, 30)), blocked=blocked)
    # a one-expansion budget cannot reach the goal, so had a search run it would
    # raise BudgetExceeded; Unreachable proves the refusal came first
    with pytest.raises(BudgetExceeded):
        plan(t, (0, 0), (29, 29), options=opts(algorithm, max_expansions=1))
    with pytest.raises(Unreachable) as info:
        plan(t, (0, 0), (15, 15), options=opts(algorithm, max_expansions=1))
    assert info.value.code == "unreachable"
    assert "(0, 0)" in str(info.value) and "(15, 15)" in str(info.value)
    with pytest.raises(Unreachable):
        plan(t, (15, 15), (0, 0), options=opts(algorithm, max_expansions=1))


def test_unreachable_names_the_constraints() -> None:
    t = Terrain(np.array([[0.0, 1.0]]))  # 100 % grade
    with pytest.raises(Unreachable) as info:
        plan(t, (0, 0), (1, 0), options=opts("exact", connectivity=4))
    assert "15 %" in str(info.value) and "4 moves" in str(info.value)


# -- budgets ------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("budget", [5, 6])
def test_budget_expansions(algorithm: str, budget: int) -> None:
    with pytest.raises(BudgetExceeded) as info:
        plan(flat(200), (0, 0), (199, 199), options=opts(algorithm, max_expansions=budget))
    err = info.value
    assert err.code == "budget_exceeded"
    assert err.reason == "expansions"
    assert f"{budget} expansions" in str(err)
    # the budget is reached and not overrun
    assert err.nodes_expanded == budget, (algorithm, budget, err.nodes_expanded)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_budget_large_enough_is_not_an_error(algorithm: str) -> None:
    r = plan(flat(200), (0, 0), (199, 199), options=opts(algorithm, max_expansions=10**6))
    assert r.cells[-1] == (199, 199)
    assert r.nodes_expanded <= 10**6


def test_budget_time() -> None:
    # corner to corner of a 1500 x 1500 flat map, behind a wall that leaves only a gap at
    # the far end of row 750: the search needs far more than 4096 expansions (the clock
    # is read every 4096), and the 1 microsecond budget is gone by the first reading
    n = 1500
    blocked = np.zeros((n, n), bool)
    blocked[n // 2, : n - 1] = True
    t = Terrain(np.zeros((n, n)), blocked=blocked)
    with pytest.raises(BudgetExceeded) as info:
        plan(t, (0, 0), (n - 1, n - 1), options=opts("exact", max_time_s=1e-6))
    err = info.value
    assert err.code == "budget_exceeded"
    assert err.reason == "time"
    assert "1e-06 s" in str(err)
    assert err.nodes_expanded > 0


# -- bad options --------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "field", "named"), [
    ({"algorithm": "dijkstra"}, "algorithm", "'dijkstra'"),
    ({"alpha": 1.5}, "alpha", "1.5"),
    ({"alpha": -0.1}, "alpha", "-0.1"),
    ({"alpha": "auto"}, "alpha", "'auto'"),
    ({"alpha": True}, "alpha", "True"),
    ({"algorithm": "exact", "alpha": 0.5}, "alpha", "alpha"),
    ({"algorithm": "exact", "alpha": "dynamic"}, "alpha", "alpha"),
    ({"heuristic": "manhattan"}, "heuristic", "'manhattan'"),
    ({"max_expansions": 0}, "max_expansions", "0"),
    ({"max_expansions": -3}, "max_expansions", "-3"),
    ({"max_expansions": 2.5}, "max_expansions", "2.5"),
    ({"max_time_s": 0}, "max_time_s", "0"),
    ({"max_time_s": float("inf")}, "max_time_s", "inf"),
    ({"connectivity": 6}, "connectivity", "6"),
])
def test_bad_request(kwargs: dict[str, object], field: str, named: str) -> None:
    with pytest.raises(InvalidOptions) as info:
        PlanOptions(**kwargs)  # type: ignore[arg-type]
    err = info.value
    assert err.code == "bad_request"
    assert err.field == field
    assert field in str(err)
    assert named in str(err)
    assert isinstance(err, PlannerError) and isinstance(err, ValueError)


def test_good_options_accepted() -> None:
    for kw in [{"algorithm": "exact", "alpha": 0}, {"alpha": 0}, {"alpha": 1},
               {"alpha": "dynamic"}, {"connectivity": 4}, {"max_expansions": 1},
               {"max_time_s": 0.5}, {"heuristic": "elevation"}]:
        PlanOptions(**kw)  # type: ignore[arg-type]


# -- start == goal ------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_start_equals_goal(small: Terrain, algorithm: str) -> None:
    r = plan(small, (2, 1), (2, 1), options=opts(algorithm, max_expansions=1))
    assert r.cells == ((2, 1),)
    assert r.waypoints == ((104.0, 202.0, 0.0),)
    assert (r.cost, r.length_m, r.eta_s) == (0.0, 0.0, 0.0)
    r2 = plan(small, "shovel", (0, 0), options=opts(algorithm))
    assert r2.cells == ((0, 0),) and r2.cost == 0.0
