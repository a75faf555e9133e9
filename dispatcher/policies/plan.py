"""The two-stage production plan (White and Olson 1986, as in Modular Mining's DISPATCH).

Stage 1, :func:`solve_plan`: a linear programme over flow rates ``f[s, d]``,
truck loads per hour on each allowed path from shovel ``s`` to destination
``d`` (``scipy.optimize.linprog``, method ``"highs"``)::

    maximise    sum f[s, d] * payload_t                                 (t/h)
    subject to  sum_d f[s, d] * load_s / 3600 <= 1                      each shovel loads
                sum_d f[s, d] * payload_t <= dig_rate_tph[s]            if given
                sum_s f[s, d] * dump_s / 3600 <= 1                      each destination dumps
                sum_s f[s, d] * payload_t <= capacity_tph[d]            if given
                sum f[s, d] * cycle_s[s, d] / 3600 <= trucks            the fleet
                f >= 0, and f[s, d] only where s may send to d

    cycle_s[s, d] = trip(d, s) + load_s + trip(s, d) + dump_s

Stage 2, :func:`neediest`: a freed truck takes the path whose next planned load
is most overdue by the time the truck could get there.

Notes
-----
The LP is a steady-state bound on flow, not a schedule: queues, bunching,
traffic, the trip from the park and the shift's start and end are not in it,
so a fleet that dispatches by it gets at most ``tph`` and usually less. Its
optimum in t/h is exact; the flows that reach it need not be unique (any
optimal split is as good to the LP), and neither are the dual values
:class:`Bound` reports when the optimum is degenerate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np
from scipy.optimize import linprog

from dispatcher.policies.view import BadView, Choice, FleetView, FreeTruck, NoPlan

__all__ = ["Bound", "ProductionPlan", "neediest", "solve_plan"]

_TOL = 1e-9
Kind = Literal["shovel", "destination", "fleet"]
Limit = Literal["loading", "dig rate", "dumping", "capacity", "trucks"]


@dataclass(frozen=True)
class Bound:
    """A constraint that limits the plan: relaxing it would raise the optimum.

    ``kind`` is ``"shovel"``, ``"destination"`` or ``"fleet"``; ``name`` the place
    (``""`` for the fleet); ``limit`` one of ``"loading"``, ``"dig rate"``,
    ``"dumping"``, ``"capacity"``, ``"trucks"``. ``gain_tph`` is the LP's dual
    value: t/h gained per unit relaxed (per truck for the fleet, per t/h for a
    rate cap, per hour of work an hour for loading and dumping).
    """

    kind: Kind
    name: str
    limit: Limit
    gain_tph: float


@dataclass(frozen=True)
class ProductionPlan:
    """Stage 1's answer: the flows on each path and what they add up to.

    Parameters
    ----------
    loads_per_h : ``f[s, d]`` on every allowed path (0.0 where the plan sends nothing).
    cycle_s : each path's cycle (empty return, load, haul, dump), seconds.
    tph : the plan's tonnes per hour, ``sum f * payload_t``.
    shovel_tph, destination_tph : planned t/h at each shovel and destination.
    trucks_needed : trucks the flows keep busy, ``sum f * cycle_s / 3600``.
    binding : the constraints with a nonzero dual value, in the order of the
        module docstring (shovels, destinations by name, then the fleet).
    """

    loads_per_h: Mapping[tuple[str, str], float]
    cycle_s: Mapping[tuple[str, str], float]
    tph: float
    shovel_tph: Mapping[str, float]
    destination_tph: Mapping[str, float]
    trucks_needed: float
    binding: tuple[Bound, ...]

    @property
    def limited_by(self) -> tuple[str, ...]:
        """What limits the plan, of ``("shovels", "destinations", "fleet")``."""
        kinds = {b.kind for b in self.binding}
        return tuple(k + ("" if k == "fleet" else "s")
                     for k in ("shovel", "destination", "fleet") if k in kinds)


def solve_plan(view: FleetView) -> ProductionPlan:
    """Stage 1: the flows that maximise t/h within the shovels, destinations and fleet.

    Reads only the static parts of ``view`` (load and dump times, rate caps,
    travel, payload, number of trucks); queues and the clock are not used.

    Raises
    ------
    NoPlan : the LP failed, or its optimum moves nothing (under a millionth of a
        load an hour: every path capped at 0 t/h).
    BadView : a travel time is missing.

    >>> from dispatcher.policies.view import ShovelView, DestinationView
    >>> view = FleetView(0.0, {"S": ShovelView("S", 120.0, destinations=("W",))},
    ...                  {"W": DestinationView("W", 60.0)},
    ...                  {("S", "W"): 600.0, ("W", "S"): 420.0}, payload_t=100.0, trucks=2)
    >>> plan = solve_plan(view)     # cycle 1200 s: 2 trucks make 6 loads an hour
    >>> round(plan.tph, 6), plan.limited_by
    (600.0, ('fleet',))
    """
    paths = view.paths()
    column = {p: i for i, p in enumerate(paths)}
    payload = view.payload_t
    cycle = {(s, d): view.trip_s(d, s) + view.shovels[s].load_s + view.trip_s(s, d)
             + view.destinations[d].dump_s for s, d in paths}

    rows: list[np.ndarray] = []
    rhs: list[float] = []
    labels: list[tuple[Kind, str, Limit]] = []

    def add(coeffs: Mapping[tuple[str, str], float], bound: float,
            label: tuple[Kind, str, Limit]) -> None:
        row = np.zeros(len(paths))
        for p, a in coeffs.items():
            row[column[p]] = a
        rows.append(row)
        rhs.append(bound)
        labels.append(label)

    for name in sorted(view.shovels):
        s = view.shovels[name]
        mine = [p for p in paths if p[0] == name]
        add({p: s.load_s / 3600.0 for p in mine}, 1.0, ("shovel", name, "loading"))
        if s.dig_rate_tph is not None:
            add({p: payload for p in mine}, s.dig_rate_tph, ("shovel", name, "dig rate"))
    for name in sorted(view.destinations):
        d = view.destinations[name]
        into = [p for p in paths if p[1] == name]
        if not into:
            continue
        add({p: d.dump_s / 3600.0 for p in into}, 1.0, ("destination", name, "dumping"))
        if d.capacity_tph is not None:
            add({p: payload for p in into}, d.capacity_tph, ("destination", name, "capacity"))
    add({p: cycle[p] / 3600.0 for p in paths}, float(view.trucks), ("fleet", "", "trucks"))

    result = linprog(-payload * np.ones(len(paths)), A_ub=np.array(rows), b_ub=np.array(rhs),
                     bounds=(0.0, None), method="highs")
    if result.status != 0:
        raise NoPlan(f"the production plan's LP failed: {result.message}")
    tph = float(-result.fun)
    if tph <= 1e-6 * payload:  # under a millionth of a load an hour
        raise NoPlan(f"the production plan moves nothing ({tph:.3g} t/h): every path is "
                     f"capped at 0 t/h")

    flows = {p: max(float(result.x[column[p]]), 0.0) for p in paths}
    gains = -np.asarray(result.ineqlin.marginals, dtype=float)
    binding = tuple(Bound(kind, name, limit, float(g))
                    for (kind, name, limit), g in zip(labels, gains, strict=True)
                    if g > _TOL * max(1.0, tph))
    shovel_tph = {n: sum(f * payload for (s, _), f in flows.items() if s == n)
                  for n in sorted(view.shovels)}
    destination_tph = {n: sum(f * payload for (_, d), f in flows.items() if d == n)
                       for n in sorted(view.destinations)}
    return ProductionPlan(
        loads_per_h=MappingProxyType(flows), cycle_s=MappingProxyType(cycle), tph=tph,
        shovel_tph=MappingProxyType(shovel_tph), destination_tph=MappingProxyType(destination_tph),
        trucks_needed=sum(f * cycle[p] / 3600.0 for p, f in flows.items()), binding=binding)


def neediest(plan: ProductionPlan, truck: FreeTruck, view: FleetView,
             sent: Mapping[tuple[str, str], int], since_s: float) -> Choice:
    """Stage 2: the planned path whose next load is most overdue when ``truck`` gets there.

    For each path with ``f = plan.loads_per_h[s, d] > 0``, with ``n = sent[s, d]``
    loads sent on it since ``since_s`` (sent, not only delivered: trucks on the
    way count) and ``a = now_s + trip(truck.at, s)`` when the truck would reach
    the shovel::

        due(s, d)      = since_s + (n + 1) * 3600 / f     the path's next planned load
        late_s(s, d)   = a - due(s, d)
                       = (P - n - 1) * 3600 / f,  with P = f * (a - since_s) / 3600

    The truck takes the path of largest ``late_s``; ties go to the first (s, d)
    by name. ``P - n`` is the gap against the plan in loads (planned by the
    time of arrival, less sent); dividing by the rate compares a 20-load and a
    2-load path in time, and keeps the plan's split when trucks free up faster
    than the plan uses them (a gap in loads would then drift to an even split).

    Notes
    -----
    Queues are not looked at: that is the plan's job, on average, and the
    reactive policies' job now. A farther shovel means a later arrival and so a
    more overdue path: among equally needy paths the rule leans far.
    """
    if not math.isfinite(since_s) or since_s > view.now_s:
        raise BadView(f"since_s must be a finite time at or before now_s={view.now_s}, "
                      f"not {since_s!r}", field="since_s")
    for path, n in sent.items():
        if path not in plan.loads_per_h:
            raise BadView(f"sent names {path!r}, not a path of the plan", field="sent")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise BadView(f"sent[{path!r}] must be an integer >= 0, not {n!r}", field="sent")
    top = max(plan.loads_per_h.values(), default=0.0)
    planned = sorted(p for p, f in plan.loads_per_h.items() if f > _TOL * top)
    if not planned:
        raise NoPlan("the plan sends nothing on any path")
    for s, d in planned:
        if s not in view.shovels or d not in view.destinations:
            raise BadView(f"the plan's path {s!r} -> {d!r} is not in the view", field="plan")

    def late_s(path: tuple[str, str]) -> float:
        arrive = view.now_s + view.trip_s(truck.at, path[0])
        return arrive - (since_s + (sent.get(path, 0) + 1) * 3600.0 / plan.loads_per_h[path])

    s, d = min(planned, key=lambda p: -late_s(p))  # min keeps the first of equals: by name
    return Choice(s, d)
