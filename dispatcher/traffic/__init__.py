"""Traffic: which stretch of its route each truck may drive now (issue 15).

:mod:`dispatcher.traffic.network` maps a route onto the road network's
resources (lanes, single lanes, junctions); :mod:`dispatcher.traffic.manager`
grants clearances over them so that no two trucks meet on a single lane, share
a junction or close up within the following distance, without deadlock on a
tree-shaped road network (the proof is in the manager's docstring). Pure: no
threads, no bus.
"""

from dispatcher.traffic.manager import Clearance, TrafficManager, TrafficRules
from dispatcher.traffic.network import Resource, Span, TrafficMap

__all__ = ["Clearance", "Resource", "Span", "TrafficManager", "TrafficMap", "TrafficRules"]
