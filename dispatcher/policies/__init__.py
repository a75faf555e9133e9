"""Dispatch policies: pure functions from the fleet's state to where a freed truck goes.

A truck frees up at a dump, or at the park at shift start; a policy names the
shovel it loads at and the destination (a dump or the crusher) it hauls to.
Nothing here touches a thread, the bus, the clock or the planner: the caller
builds a :class:`FleetView` and carries the :class:`Choice` out.

- :mod:`~dispatcher.policies.view`: the views, :class:`FreeTruck`, :class:`Choice`
  and the error tree (:class:`PolicyError`);
- :mod:`~dispatcher.policies.rules`: :data:`POLICIES` and :func:`choose`, the
  reactive rules after openmines 0.2.0;
- :mod:`~dispatcher.policies.plan`: the production plan (an LP) and its
  stage-2 rule :func:`neediest`.

Not wired yet: the dispatcher service and the simulation use these in a later
step. The rules, their caveats and where they differ from openmines:
docs/POLICIES.md.
"""

from dispatcher.policies.plan import Bound, ProductionPlan, neediest, solve_plan
from dispatcher.policies.rules import (
    POLICIES,
    choose,
    choose_destination,
    group_sizes,
    shovel_for,
)
from dispatcher.policies.view import (
    BadView,
    Choice,
    DestinationView,
    FleetView,
    FreeTruck,
    NoPlan,
    PolicyError,
    ShovelView,
    TravelTimes,
    UnknownPolicy,
)

__all__ = [
    "POLICIES",
    "BadView",
    "Bound",
    "Choice",
    "DestinationView",
    "FleetView",
    "FreeTruck",
    "NoPlan",
    "PolicyError",
    "ProductionPlan",
    "ShovelView",
    "TravelTimes",
    "UnknownPolicy",
    "choose",
    "choose_destination",
    "group_sizes",
    "neediest",
    "shovel_for",
    "solve_plan",
]
