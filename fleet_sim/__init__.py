"""fleet_sim: a discrete-event (simpy) fleet of haul trucks, shovels and dumps.

Trucks drive the dispatcher's routes under the planner's slope-speed model
(one physics model for planner and sim), report TruckState and TripReport, and
a mine control issues HaulTasks from the site's shift plan. See docs/FLEET_SIM.md.

Imports from the dispatcher are limited to ``dispatcher.protocol``, the
``dispatcher.transport`` seam and ``dispatcher.errors`` (the one error mapping).
"""

from fleet_sim.config import DEMO_FEED, Feed, ShiftPlan, StationSpec, TruckSpec, trucks_from_site
from fleet_sim.direct_link import PlannerLink
from fleet_sim.kinematics import LegTimes, leg_times
from fleet_sim.link import BusLink, DispatchLink, RouteIn, StatusIn
from fleet_sim.model import (
    DispatcherTimeout,
    DumpRecord,
    PathUse,
    ServiceRecord,
    SimResult,
    Simulation,
    TripRecord,
)

__all__ = [
    "DEMO_FEED",
    "BusLink",
    "DispatchLink",
    "DispatcherTimeout",
    "DumpRecord",
    "Feed",
    "LegTimes",
    "PathUse",
    "PlannerLink",
    "RouteIn",
    "ServiceRecord",
    "ShiftPlan",
    "SimResult",
    "Simulation",
    "StationSpec",
    "StatusIn",
    "TripRecord",
    "TruckSpec",
    "leg_times",
    "trucks_from_site",
]
