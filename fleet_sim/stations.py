"""Shovels and dumps: one simpy queue each, and where the simulation has learnt they are.

A station is a :class:`StationSpec` (how long a service takes) and a
``simpy.Resource(capacity=1)`` (one truck at a time). :class:`Stations` makes
each named station once, on first use, from the shift plan (a name the plan
does not list gets the plan's default time), and keeps the places of the
stations whose routes it has seen (:meth:`Stations.learn`), so that a task
this mine control did not issue can be served at the nearest known one
(:meth:`Stations.near`, choosing with the pure :func:`nearest`).

Caveat: the places come only from routes (the sim has no map of the site), so
only the plan's feeds' stations can ever be known, and only once an own task
for them has been routed.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Literal

import simpy

from dispatcher.protocol import Route
from fleet_sim.config import Feed, ShiftPlan, StationSpec

__all__ = ["Kind", "Place", "Station", "Stations", "nearest"]

log = logging.getLogger(__name__)

Kind = Literal["shovel", "dump"]
Place = tuple[float, float, float]


class Station:
    """A shovel or a dump: its spec and its one-truck-at-a-time queue."""

    def __init__(self, env: simpy.Environment, spec: StationSpec) -> None:
        self.spec = spec
        self.resource = simpy.Resource(env, capacity=1)


def nearest(known: Mapping[str, Place], point: Place) -> str:
    """The name in ``known`` horizontally nearest to ``point`` (ties: the first in order).

    >>> nearest({"a": (0.0, 0.0, 0.0), "b": (10.0, 0.0, 50.0)}, (7.0, 1.0, 0.0))
    'b'

    Notes
    -----
    Height is not looked at, and there is no distance limit. ``known`` must not
    be empty.
    """
    return min(known, key=lambda n: (known[n][0] - point[0]) ** 2 + (known[n][1] - point[1]) ** 2)


class Stations:
    """The shift's stations by name, made on first use, and the places learnt from routes.

    Parameters
    ----------
    env
        The simulation's clock (each station's queue lives on it).
    plan
        Where the station specs come from (:meth:`ShiftPlan.station`).
    """

    def __init__(self, env: simpy.Environment, plan: ShiftPlan) -> None:
        self.env = env
        self.plan = plan
        self._by_name: dict[str, Station] = {}
        # where stations are (world m), learnt from own tasks' routes: kind -> name -> point
        self._places: dict[Kind, dict[str, Place]] = {"shovel": {}, "dump": {}}

    def get(self, name: str, kind: Kind) -> Station:
        """The station ``name`` (made from the plan on first use)."""
        st = self._by_name.get(name)
        if st is None:
            st = self._by_name[name] = Station(self.env, self.plan.station(name, kind))
        return st

    def near(self, point: Place, kind: Kind, truck_id: str, task_id: str | None) -> Station:
        """The known station of ``kind`` horizontally nearest to ``point`` (for a foreign task).

        Notes
        -----
        A station's place is learnt from this mine control's own tasks: where
        their ``to_origin`` legs (shovels) and hauls (dumps) end, from the
        first routes received. So only the plan's feeds' stations can be
        known, and only once a task for them has been routed. There is no
        distance limit: a foreign load far from every shovel still queues at
        the nearest one. With no station of that kind known, the truck is
        served at once (a station of its own, ``(no shovel)`` or ``(no dump)``:
        no queue) in the plan's default time for that kind (a shovel's
        ``ceil(payload / 40) * 30 s``, 60 s at a dump), said in a log line.
        """
        known = self._places[kind]
        if not known:
            spec = self.plan.station(f"(no {kind})", kind)
            log.warning("truck %s: task %s: no %s station known near (%.1f, %.1f); served "
                        "with no queue in the default time", truck_id, task_id, kind,
                        point[0], point[1])
            return Station(self.env, spec)
        return self.get(nearest(known, point), kind)

    def learn(self, feed: Feed, legs: Mapping[str, Route]) -> None:
        """Note where the feed's shovel and dump are: where its first routes to them end."""
        ends: tuple[tuple[Kind, str, str], ...] = (("shovel", feed.shovel, "to_origin"),
                                                   ("dump", feed.destination, "haul"))
        for kind, name, leg in ends:
            x, y, z = legs[leg].waypoints[-1]
            self._places[kind].setdefault(name, (float(x), float(y), float(z)))
