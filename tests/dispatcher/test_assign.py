"""Truck assignment and ownership as plain functions: no threads, no bus, no planner.

Oracles: brute force over the same inputs (every ordering, every candidate),
and relations that must hold whatever the ids (permutations, membership).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.ndimage import binary_dilation

from dispatcher.protocol import Error, ErrorCode
from dispatcher.service.assign import Assign, Fail, Retry, choose, is_free, next_task
from dispatcher.service.ownership import task_owner, truck_owner
from dispatcher.service.terrain import crosses, touching

IDS = st.text(alphabet="abcdefghij0123456789-", min_size=1, max_size=8)
UNREACHABLE = Error(code=ErrorCode.UNREACHABLE, message="walled in")
BLOCKED = Error(code=ErrorCode.START_BLOCKED, message="start blocked")


@dataclass
class Truck:
    truck_id: str
    alive: bool = True
    offline: bool = False
    task_id: str | None = None
    foreign_task: str | None = None
    stuck: bool = False


# -- ownership ------------------------------------------------------------------------------
@given(truck=IDS, alive=st.sets(IDS, min_size=1, max_size=6), data=st.data())
def test_a_truck_has_one_owner_among_the_alive_whatever_their_order(truck, alive, data) -> None:
    order = data.draw(st.permutations(sorted(alive)))
    owner = truck_owner(truck, order)
    assert owner in alive
    assert owner == sorted(alive)[zlib.crc32(truck.encode()) % len(alive)]  # the documented rule


def test_one_dispatcher_owns_every_truck_and_none_is_an_error() -> None:
    assert {truck_owner(f"truck-{i}", ["d1"]) for i in range(50)} == {"d1"}
    with pytest.raises(ValueError, match="no dispatcher"):
        truck_owner("truck-1", [])


def test_trucks_split_between_dispatchers() -> None:
    owners = [truck_owner(f"truck-{i}", ["d1", "d2", "d3"]) for i in range(60)]
    assert set(owners) == {"d1", "d2", "d3"}  # 60 trucks: each of the three gets some


@given(fleet=st.sets(IDS, min_size=1, max_size=8), alive=st.sets(IDS, min_size=1, max_size=4),
       key=IDS)
def test_task_owner(fleet, alive, key) -> None:
    truck_owners = {truck_owner(t, alive) for t in fleet}
    for t in fleet:  # a named task goes to its truck's owner
        assert task_owner(key, t, fleet, alive) == truck_owner(t, alive)
    # unnamed or unknown truck: one of the dispatchers that own trucks, the same for every
    # caller, whatever the truck named
    unnamed = task_owner(key, None, fleet, alive)
    assert unnamed in truck_owners
    assert task_owner(key, "not-in-the-fleet!", fleet, alive) == unnamed


def test_task_owner_without_a_fleet_is_any_alive_dispatcher() -> None:
    assert task_owner("t1", None, [], ["d1", "d2"]) in {"d1", "d2"}


# -- which task next ------------------------------------------------------------------------
@given(prios=st.lists(st.integers(0, 3), min_size=0, max_size=10))
def test_next_task_is_the_highest_priority_then_the_oldest(prios) -> None:
    pending = [f"t{i}" for i in range(len(prios))]
    priority = dict(zip(pending, prios, strict=True))
    order = sorted(range(len(pending)), key=lambda i: (-prios[i], i))  # the oracle
    got = []
    while (task := next_task(pending, priority)) is not None:
        got.append(task)
    assert got == [f"t{i}" for i in order] and pending == []


# -- which trucks are free --------------------------------------------------------------------
@pytest.mark.parametrize(("truck", "owned", "free"), [
    (Truck("t1"), True, True),
    (Truck("t1"), False, False),                         # another dispatcher's
    (Truck("t1", alive=False), True, False),             # no token (yet)
    (Truck("t1", alive=False, offline=True), True, False),
    (Truck("t1", task_id="a"), True, False),             # busy, or reserved for a candidate
    (Truck("t1", foreign_task="b"), True, False),        # another dispatcher gave it a task
    (Truck("t1", stuck=True), True, False),              # got nowhere on its last task
])
def test_is_free(truck: Truck, owned: bool, free: bool) -> None:
    assert is_free(truck, lambda _: owned) is free


# -- choosing among the candidates' answers -----------------------------------------------------
ANSWERS = st.dictionaries(IDS, st.one_of(st.floats(0, 1e4), st.sampled_from([UNREACHABLE,
                                                                              BLOCKED])),
                          min_size=1, max_size=6)


@given(answers=ANSWERS, data=st.data())
def test_choose_against_brute_force(answers, data) -> None:
    still = data.draw(st.sets(st.sampled_from(sorted(answers))))
    decision = choose(answers, lambda t: t in still)
    routed = [(eta, t) for t, eta in answers.items() if t in still and isinstance(eta, float)]
    if not still:
        assert decision == Retry()
    elif not routed:
        assert isinstance(decision, Fail)
        assert decision.error == next(a for a in answers.values() if isinstance(a, Error))
    else:
        assert decision == Assign(min(routed)[1])
        assert all(answers[decision.truck_id] <= eta for eta, _ in routed)


def test_choose_breaks_ties_by_truck_id() -> None:
    assert choose({"b": 5.0, "a": 5.0, "c": 7.0}, lambda t: True) == Assign("a")


# -- which routes a terrain change touches --------------------------------------------------------
@given(st.lists(st.tuples(st.integers(0, 7), st.integers(0, 5)), max_size=6))
def test_touching_is_the_3x3_dilation(cells) -> None:
    changed = np.zeros((6, 8), bool)
    for c, r in cells:
        changed[r, c] = True
    assert np.array_equal(touching(changed),
                          binary_dilation(changed, structure=np.ones((3, 3), bool)))


def test_crosses() -> None:
    touched = np.zeros((4, 4), bool)
    touched[2, 1] = True  # row 2, column 1
    assert crosses(np.array([[0, 0], [1, 1], [1, 2]]), touched)
    assert not crosses(np.array([[0, 0], [2, 1], [2, 2]]), touched)
