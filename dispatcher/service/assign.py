"""Truck assignment: pure functions from the fleet's state to a decision.

The task book (:mod:`dispatcher.service.tasks`) carries the decisions out;
nothing here touches a thread, the bus or the planner.

How an unnamed task gets a truck
--------------------------------
1. :func:`next_task` takes the waiting task of highest priority, oldest
   first among equals.
2. Each truck :func:`is_free` for it (owned by this dispatcher, alive,
   without a task of any dispatcher) gets a candidate plan from where it is
   to the task's origin.
3. :func:`choose` picks among the answers: the smallest ETA (ties by truck
   id) among trucks still free; no truck still free: wait again; free trucks
   but no route from any: fail with the first planner error.

Notes
-----
This is openmines' "nearest" rule: good for one task at a time, not optimal
for the fleet (a truck sent now may be the best one for the next task too).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, MutableSequence
from dataclasses import dataclass
from typing import Protocol

from dispatcher.protocol import Error, ErrorCode

__all__ = ["Assign", "Fail", "Retry", "TruckLike", "choose", "is_free", "next_task"]


class TruckLike(Protocol):
    """What assignment reads of a truck."""

    @property
    def truck_id(self) -> str: ...
    @property
    def alive(self) -> bool: ...
    @property
    def offline(self) -> bool: ...
    @property
    def task_id(self) -> str | None: ...
    @property
    def foreign_task(self) -> str | None: ...
    @property
    def stuck(self) -> bool: ...


@dataclass(frozen=True)
class Assign:
    """Give the task to ``truck_id``."""

    truck_id: str


@dataclass(frozen=True)
class Retry:
    """Every candidate was taken meanwhile: the task waits at the front of the queue."""


@dataclass(frozen=True)
class Fail:
    """No free truck can reach the origin."""

    error: Error


Decision = Assign | Retry | Fail


def is_free(truck: TruckLike, owns: Callable[[str], bool]) -> bool:
    """Alive, owned by this dispatcher, without a task of any dispatcher, and not stuck
    (a task was taken off it for getting nowhere, and it has not moved since)."""
    return (truck.alive and not truck.offline and truck.task_id is None
            and truck.foreign_task is None and not truck.stuck and owns(truck.truck_id))


def next_task(pending: MutableSequence[str], priority: Mapping[str, int]) -> str | None:
    """Pop the waiting task to offer next: highest priority, then the oldest.

    >>> q = ["a", "b", "c"]
    >>> next_task(q, {"a": 0, "b": 5, "c": 5}), q
    ('b', ['a', 'c'])
    """
    if not pending:
        return None
    best = min(range(len(pending)), key=lambda i: (-priority[pending[i]], i))
    return pending.pop(best)


def choose(etas: Mapping[str, float | Error], still_free: Callable[[str], bool]) -> Decision:
    """Pick a truck from the candidates' answers (an ETA to the origin, or why not).

    >>> e = Error(code=ErrorCode.UNREACHABLE, message="walled in")
    >>> choose({"t1": 40.0, "t2": 30.0, "t3": e}, lambda t: True)
    Assign(truck_id='t2')
    >>> choose({"t1": 40.0}, lambda t: False)
    Retry()
    >>> choose({"t3": e}, lambda t: True).error.code.value
    'unreachable'
    """
    free = {t: a for t, a in etas.items() if still_free(t)}
    if not free:
        return Retry()
    routed = {t: a for t, a in free.items() if not isinstance(a, Error)}
    if not routed:
        errors = [a for a in etas.values() if isinstance(a, Error)]
        return Fail(errors[0] if errors else Error(
            code=ErrorCode.UNREACHABLE, message="no alive truck can reach the origin"))
    return Assign(min(routed, key=lambda t: (routed[t], t)))
