"""The per-thread search arrays (``planner.kernels.workspace``): reused, reset, never shared.

Every kernel must hand its thread's arrays back with ``state`` all ``UNSEEN``,
whatever way the search ended (found, budget, meeting, start next to goal), or
the next query on the thread would read a stale cell; and threads planning at
once must get the answers one thread gets.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from planner import ALGORITHMS, BudgetExceeded, PlanOptions, Terrain, plan
from planner.kernels import UNSEEN, workspace
from planner.synthetic import build_open_pit


def rough(seed: int, rows: int = 60, cols: int = 80) -> Terrain:
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(0.0, 0.05, (rows, cols)), axis=1)
    return Terrain(z, blocked=rng.random((rows, cols)) < 0.08)


def queries(t: Terrain, seed: int, count: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    rng = np.random.default_rng(seed)
    free = [(int(c), int(r)) for r, c in np.argwhere(~t.blocked)]
    return [(free[i], free[j]) for i, j in rng.integers(0, len(free), (count, 2))]


def outcome(t: Terrain, start: tuple[int, int], goal: tuple[int, int],
            options: PlanOptions) -> tuple[object, ...]:
    try:
        r = plan(t, start, goal, options=options)
    except Exception as exc:  # refusals and budget stops are outcomes too
        return (getattr(exc, "code", type(exc).__name__),)
    return r.cells, r.cost, r.nodes_expanded


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_state_is_all_unseen_after_every_kind_of_search(algorithm: str) -> None:
    t = rough(3)
    budgets = (None, 1, 2, 7, 50)
    for i, (s, g) in enumerate(queries(t, 4, 40)):
        options = PlanOptions(algorithm=algorithm,  # type: ignore[arg-type]
                              max_expansions=budgets[i % len(budgets)],
                              balance="smaller_open" if i % 2 else "alternate")
        outcome(t, s, g, options)
        state = workspace(0, 1)[0]
        assert (state == UNSEEN).all(), (algorithm, s, g, options.max_expansions)


def test_a_smaller_grid_after_a_larger_one_reuses_the_arrays() -> None:
    big, small = rough(5, 90, 90), rough(6, 20, 30)
    options = PlanOptions(algorithm="bidirectional")
    first = [outcome(small, s, g, options) for s, g in queries(small, 7, 10)]
    for s, g in queries(big, 8, 5):
        outcome(big, s, g, options)
    arrays = workspace(0, 2)
    assert arrays[0].shape[1] >= (big.rows + 2) * (big.cols + 2)
    assert [outcome(small, s, g, options) for s, g in queries(small, 7, 10)] == first
    assert workspace(0, 2)[0] is arrays[0]  # not reallocated for the smaller grid
    stops = [outcome(big, s, g, PlanOptions(algorithm="exact", max_expansions=3))
             for s, g in queries(big, 10, 10)]
    assert (BudgetExceeded.code,) in stops  # stops on the big grid leave it clean too
    assert (workspace(0, 1)[0] == UNSEEN).all()


def test_threads_planning_at_once_get_the_answers_of_one_thread() -> None:
    pit = build_open_pit(120, 2.0, seed=1)
    t = getattr(pit, "terrain", pit)
    jobs = [(s, g, PlanOptions(algorithm=a))  # type: ignore[arg-type]
            for s, g in queries(t, 9, 6) for a in ALGORITHMS]
    serial = [outcome(t, s, g, o) for s, g, o in jobs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(3):
            assert list(pool.map(lambda job: outcome(t, *job), jobs)) == serial
