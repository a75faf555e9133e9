"""fleet_sim: a discrete-event (simpy) fleet of haul trucks, shovels and dumps.

Trucks drive the dispatcher's routes under the planner's slope-speed model
(one physics model for planner and sim), report TruckState and TripReport, and
a mine control issues HaulTasks from the site's shift plan. See docs/FLEET_SIM.md.

Imports from the project are limited to ``dispatcher.protocol``, the
``dispatcher.transport`` seam and the planner's physics (``planner.vehicle``,
and ``planner.hillshade`` for the routes plot): the simulation is a client of
the dispatcher like any other. To run a shift without a network, put the
dispatcher itself on an in-memory bus (``dispatcher.server.in_process``).
"""

from fleet_sim.config import DEMO_FEED, Feed, ShiftPlan, StationSpec, TruckSpec, trucks_from_site
from fleet_sim.kinematics import LegTimes, leg_times
from fleet_sim.link import BusLink, DispatchLink, RouteIn, StatusIn
from fleet_sim.model import DispatcherTimeout, Simulation
from fleet_sim.records import DumpRecord, PathUse, ServiceRecord, SimResult, TripRecord

__all__ = [
    "DEMO_FEED",
    "BusLink",
    "DispatchLink",
    "DispatcherTimeout",
    "DumpRecord",
    "Feed",
    "LegTimes",
    "PathUse",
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
