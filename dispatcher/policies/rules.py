"""Dispatch policies: which shovel a freed truck goes to, and where its load goes after.

Each policy is a pure function of a :class:`~dispatcher.policies.view.FleetView`
and the :class:`~dispatcher.policies.view.FreeTruck`; :func:`choose` picks it by
name. Ties go to the first name in sorted order, so a decision repeats exactly.

For a truck at place ``at`` (now ``now``), each policy takes the shovel ``s`` of
least cost, then, after loading, the allowed destination ``d`` of least cost:

- **nearest**: ``trip(at, s)``; then ``trip(s, d)``.
- **fixed-group**: the truck's group's shovel (:func:`group_sizes`); then ``trip(s, d)``.
- **shortest-queue**: ``s.coming + s.queue``; then ``d.coming + d.queue``.
- **shortest-trip**: ``max(now + trip(at, s), ready(s)) + s.load_s``; then
  ``max(t + trip(s, d), ready(d)) + d.dump_s``.
- **sptf**: ``s.coming * s.load_s + w(s)``; then ``d.coming * d.dump_s + w(d)``.
- **plan**: the path most behind the production plan
  (:func:`~dispatcher.policies.plan.neediest`).

Here ``w(p) = max(p.free_at_s - now, 0)`` is the wait the trucks at a place
cause, ``ready(p) = max(p.free_at_s, now) + p.coming * service_s`` when the place
would be free if every truck coming got there first (``service_s``: its
``load_s`` or ``dump_s``), and ``t`` when the truck leaves the shovel, loaded (the
shortest-trip estimate ``max(arrival, ready(s)) + load_s``, whatever the policy).
Only a shovel's allowed destinations are considered.

Notes
-----
Openmines 0.2.0 (``openmines/src/dispatch_algorithms/``) is the reference; where
ours differ, and why:

- **nearest** ranks by road distance there, by travel time here (the same at
  one speed; time is what matters on grades and speed limits). Its dump is the
  nearest of all dumps; here, of the shovel's allowed ones.
- **fixed-group** there fills load sites in order, each while its trucks'
  capacity is below its share, which rounds the first sites up and can leave
  the last with none (3 equal shovels, 4 trucks: 2, 2, 0). Here the counts are
  the largest-remainder split (2, 1, 1). Openmines also computes each group's
  nearest dump by straight-line distance and never uses it.
- **shortest-queue** there adds the parking-lot queue (waiting trucks, not the
  one loading) to the trucks whose target is the site, and a truck keeps that
  target after arriving: waiting trucks count twice, the loading one once.
  Here every truck counts once.
- **shortest-trip** there counts, as coming to a load site, only the trucks
  on the road from the charging site (also for a truck at a dump), and to a
  dump only those from the deciding truck's own load site; it loads at one
  average shovel's rate but counts coming loads at the whole site's. Here a shovel is
  one server and every coming truck counts, at its ``load_s``. Counting every
  coming truck as ahead is pessimistic: one arriving after this truck does not
  delay it, but the view has counts, not arrival times.
- **sptf** there adds, for a dump, the *number* of coming trucks to a wait in
  minutes (and filters the coming trucks by the deciding truck's target, not
  theirs); here both terms are seconds. For a load site it counts the trucks
  already there twice: in the coming list (their target is still the site)
  and in the queue wait. Like openmines, sptf ignores travel: a far idle
  shovel beats a near one with one truck waiting.
- The destination is chosen when the truck is freed (openmines: when it has
  loaded), with the times predicted then; :func:`choose_destination` decides
  again at the shovel with a fresh view.

These are reactive rules: each looks at one truck, none is optimal for the
fleet. The plan policy is the one with a fleet-wide target.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping

from dispatcher.policies.plan import ProductionPlan, neediest
from dispatcher.policies.view import (
    BadView,
    Choice,
    DestinationView,
    FleetView,
    FreeTruck,
    PolicyError,
    ShovelView,
    UnknownPolicy,
)

__all__ = ["POLICIES", "choose", "choose_destination", "group_sizes", "shovel_for"]

POLICIES: tuple[str, ...] = ("nearest", "fixed-group", "shortest-queue", "shortest-trip",
                             "sptf", "plan")
"""The policy names :func:`choose` knows."""


def _smallest(names: Iterable[str], cost: Callable[[str], float]) -> str:
    """The name of least cost; ties go to the first name in sorted order."""
    return min(sorted(names), key=cost)


def _wait_s(free_at_s: float, now_s: float) -> float:
    return max(free_at_s - now_s, 0.0)


def _shovel_ready_s(s: ShovelView, now_s: float) -> float:
    return max(s.free_at_s, now_s) + s.coming * s.load_s


def _dest_ready_s(d: DestinationView, now_s: float) -> float:
    return max(d.free_at_s, now_s) + d.coming * d.dump_s


def _check_policy(policy: str) -> None:
    if policy not in POLICIES:
        raise UnknownPolicy(f"unknown policy {policy!r}; known: {', '.join(POLICIES)}",
                            field="policy")


def _check_truck(truck: FreeTruck, view: FleetView) -> None:
    if truck.index >= view.trucks:
        raise BadView(f"truck {truck.truck_id!r} has index {truck.index}, outside a fleet of "
                      f"{view.trucks}", field="index")


def group_sizes(view: FleetView) -> dict[str, int]:
    """How many trucks each shovel's fixed group has: shares of productivity, whole trucks.

    A shovel's productivity is ``3600 * payload_t / load_s`` t/h, capped at its
    ``dig_rate_tph``. Its share is ``trucks * productivity / total``; each group
    gets the whole part of its share, and the trucks left over go one each to
    the largest fractional parts (ties by name). Groups are in name order:
    trucks ``0 .. n_1 - 1`` form the first shovel's group, and so on.

    >>> from dispatcher.policies.view import ShovelView, DestinationView
    >>> shovels = {n: ShovelView(n, 120.0, destinations=("W",)) for n in ("A", "B", "C")}
    >>> view = FleetView(0.0, shovels, {"W": DestinationView("W", 60.0)},
    ...                  lambda a, b: 100.0, payload_t=100.0, trucks=4)
    >>> group_sizes(view)
    {'A': 2, 'B': 1, 'C': 1}
    """
    names = sorted(view.shovels)
    rate = {}
    for n in names:
        s = view.shovels[n]
        loading = 3600.0 * view.payload_t / s.load_s
        rate[n] = loading if s.dig_rate_tph is None else min(loading, s.dig_rate_tph)
    total = sum(rate.values())
    if total <= 0:
        raise BadView("fixed-group: every shovel has a dig rate of 0 t/h", field="dig_rate_tph")
    share = {n: view.trucks * rate[n] / total for n in names}
    size = {n: math.floor(share[n]) for n in names}
    left = view.trucks - sum(size.values())
    for n in sorted(names, key=lambda n: (-(share[n] - size[n]), n))[:left]:
        size[n] += 1
    return size


def _group_of(truck: FreeTruck, view: FleetView) -> str:
    end = 0
    for name, size in group_sizes(view).items():
        end += size
        if truck.index < end:
            return name
    raise AssertionError("the groups hold every truck index")  # pragma: no cover


def shovel_for(policy: str, truck: FreeTruck, view: FleetView) -> tuple[str, float]:
    """A reactive policy's shovel for ``truck`` and when the truck would leave it, loaded.

    The leaving time (``max(arrival, ready) + load_s``, the shortest-trip
    estimate whatever the policy) is what the destination is chosen for.
    """
    _check_policy(policy)
    _check_truck(truck, view)
    now, shovels = view.now_s, view.shovels

    def arrive(s: str) -> float:
        return now + view.trip_s(truck.at, s)

    def leave(s: str) -> float:
        return max(arrive(s), _shovel_ready_s(shovels[s], now)) + shovels[s].load_s

    cost: Callable[[str], float]
    if policy == "nearest":
        cost = arrive
    elif policy == "fixed-group":
        name = _group_of(truck, view)
        return name, leave(name)
    elif policy == "shortest-queue":
        def cost(s: str) -> float:
            return shovels[s].coming + shovels[s].queue
    elif policy == "shortest-trip":
        cost = leave
    elif policy == "sptf":
        def cost(s: str) -> float:
            return shovels[s].coming * shovels[s].load_s + _wait_s(shovels[s].free_at_s, now)
    else:
        raise PolicyError(f"policy {policy!r} is not reactive: use choose()", field="policy")
    name = _smallest(shovels, cost)
    return name, leave(name)


def choose_destination(policy: str, shovel: str, view: FleetView, *,
                       depart_s: float | None = None) -> str:
    """A reactive policy's destination for a truck loaded at ``shovel``, leaving at ``depart_s``.

    ``depart_s`` defaults to ``view.now_s`` (the truck has loaded); only
    shortest-trip uses it. The plan policy picks shovel and destination together
    (:func:`choose`), so it is refused here.
    """
    _check_policy(policy)
    if shovel not in view.shovels:
        raise BadView(f"unknown shovel {shovel!r}; known: {sorted(view.shovels)}",
                      field="shovel")
    now, dests = view.now_s, view.destinations
    leave = now if depart_s is None else depart_s
    allowed = view.shovels[shovel].destinations

    cost: Callable[[str], float]
    if policy in ("nearest", "fixed-group"):
        def cost(d: str) -> float:
            return view.trip_s(shovel, d)
    elif policy == "shortest-queue":
        def cost(d: str) -> float:
            return dests[d].coming + dests[d].queue
    elif policy == "shortest-trip":
        def cost(d: str) -> float:
            arrive = leave + view.trip_s(shovel, d)
            return max(arrive, _dest_ready_s(dests[d], now)) + dests[d].dump_s
    elif policy == "sptf":
        def cost(d: str) -> float:
            return dests[d].coming * dests[d].dump_s + _wait_s(dests[d].free_at_s, now)
    else:
        raise PolicyError("the plan policy picks shovel and destination together: use choose()",
                          field="policy")
    return _smallest(allowed, cost)


def choose(policy: str, truck: FreeTruck, view: FleetView, *,
           plan: ProductionPlan | None = None, sent: Mapping[tuple[str, str], int] | None = None,
           since_s: float | None = None) -> Choice:
    """Where ``policy`` sends a freed ``truck``: a shovel, and the destination after loading.

    Parameters
    ----------
    policy : one of :data:`POLICIES`.
    truck : the freed truck (at a dump, or at the park at shift start).
    view : the fleet now; the truck itself is in none of its counts.
    plan, sent, since_s : the plan policy's inputs (ignored by the others): the
        solved plan, loads sent on each path since ``since_s`` (the plan's start).

    Raises
    ------
    UnknownPolicy : ``policy`` is not one of :data:`POLICIES`.
    BadView : an unknown place, a truck index outside the fleet, missing plan inputs.

    Notes
    -----
    The destination is chosen now, for the time the truck is predicted to leave
    the shovel; :func:`choose_destination` can decide it again at the shovel.

    >>> from dispatcher.policies.view import ShovelView, DestinationView
    >>> shovels = {"A": ShovelView("A", 120.0, queue=3, free_at_s=360.0, destinations=("W",)),
    ...            "B": ShovelView("B", 120.0, destinations=("W",))}
    >>> travel = {("W", "A"): 100.0, ("W", "B"): 300.0, ("A", "W"): 100.0, ("B", "W"): 300.0}
    >>> view = FleetView(0.0, shovels, {"W": DestinationView("W", 60.0)}, travel,
    ...                  payload_t=100.0, trucks=4)
    >>> truck = FreeTruck("t1", at="W", index=0)
    >>> choose("nearest", truck, view), choose("shortest-trip", truck, view).shovel
    (Choice(shovel='A', destination='W'), 'B')
    """
    _check_policy(policy)
    if policy == "plan":
        if plan is None or since_s is None:
            raise BadView("the plan policy needs plan= (solve_plan(view)) and since_s=",
                          field="plan")
        _check_truck(truck, view)
        return neediest(plan, truck, view, sent or {}, since_s)
    shovel, leave_s = shovel_for(policy, truck, view)
    return Choice(shovel, choose_destination(policy, shovel, view, depart_s=leave_s))
