"""What a dispatch policy reads of the fleet: frozen views, checked once, and the errors.

A view is a snapshot: the caller (later, the dispatcher service or the
simulation) builds one from its own state and hands it to a policy; nothing
here reads a clock, a thread or the bus. Times are seconds on one clock
(``now_s`` and every ``free_at_s``), durations are seconds, rates are per hour.

The errors, a branch of :mod:`dispatcher.errors`' tree under ``BadRequest`` (each has
a stable ``reason``; all are ``ValueError`` too)::

    PolicyError                 reason
    ├── BadView                 bad_view        (a view or a truck is inconsistent)
    ├── UnknownPolicy           unknown_policy  (a name not in POLICIES)
    └── NoPlan                  no_plan         (the production plan's LP has no useful optimum)

Counting convention
-------------------
``queue`` counts the trucks *at* a place (waiting, plus the one being served),
``coming`` the ones sent there and not yet arrived. The truck being dispatched
is in neither count. ``free_at_s`` is when the place will have served every
truck of its ``queue``; at or before ``now_s`` it is free now.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from dispatcher.errors import BadRequest

__all__ = ["BadView", "Choice", "DestinationView", "FleetView", "FreeTruck", "NoPlan",
           "PolicyError", "ShovelView", "TravelTimes", "UnknownPolicy"]

TravelTimes = Mapping[tuple[str, str], float] | Callable[[str, str], float]
"""Seconds from one named place to another: a mapping of ``(from, to)`` or a function."""


class PolicyError(BadRequest, ValueError):
    """Base of every policy failure: a ``bad_request`` on the wire (the dispatcher's one
    error tree, :mod:`dispatcher.errors`), and a ``ValueError`` for pure callers.
    ``reason`` is the stable kind; ``message`` is for people."""

    reason = "policy_error"


class BadView(PolicyError):
    reason = "bad_view"


class UnknownPolicy(PolicyError):
    reason = "unknown_policy"


class NoPlan(PolicyError):
    reason = "no_plan"


def _duration(value: float, what: str, *, positive: bool = False) -> None:
    ok = math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise BadView(f"{what} must be a finite number {'> 0' if positive else '>= 0'}, "
                      f"not {value!r}", field=what)


def _count(value: int, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise BadView(f"{what} must be an integer >= 0, not {value!r}", field=what)


def _rate(value: float | None, what: str) -> None:
    if value is not None:
        _duration(value, what)


def _station(v: ShovelView | DestinationView, kind: str) -> str:
    """Check what shovels and destinations share (a name, the counts, ``free_at_s``); the
    place as error messages name it."""
    if not v.name:
        raise BadView(f"a {kind} needs a name", field="name")
    where = f"{kind} {v.name!r}"
    _count(v.queue, f"{where} queue")
    _count(v.coming, f"{where} coming")
    _duration(v.free_at_s, f"{where} free_at_s")
    return where


@dataclass(frozen=True)
class ShovelView:
    """A loading unit (one shovel) and the trucks at it and on their way to it.

    Parameters
    ----------
    name : the shovel's place name (travel times use it).
    load_s : seconds to load one truck.
    queue : trucks at the shovel, the one loading included.
    coming : trucks sent to it that have not arrived.
    free_at_s : when it will have loaded its ``queue`` (same clock as ``FleetView.now_s``).
    destinations : where its material may go (ore: the crusher; waste: named dumps).
    dig_rate_tph : what the face yields in t/h, if less than loading allows; ``None``: no cap.
    """

    name: str
    load_s: float
    queue: int = 0
    coming: int = 0
    free_at_s: float = 0.0
    destinations: tuple[str, ...] = ()
    dig_rate_tph: float | None = None

    def __post_init__(self) -> None:
        where = _station(self, "shovel")
        _duration(self.load_s, f"{where} load_s", positive=True)
        _rate(self.dig_rate_tph, f"{where} dig_rate_tph")
        object.__setattr__(self, "destinations", tuple(self.destinations))
        if not self.destinations:
            raise BadView(f"{where} has no allowed destination", field="destinations")
        if len(set(self.destinations)) != len(self.destinations):
            raise BadView(f"{where} names a destination twice: {self.destinations}",
                          field="destinations")


@dataclass(frozen=True)
class DestinationView:
    """A dump or a crusher: one dumping point, its queue and the loaded trucks coming.

    ``capacity_tph`` caps what it takes in t/h (a crusher's rate); ``None``: only
    ``dump_s`` limits it.
    """

    name: str
    dump_s: float
    queue: int = 0
    coming: int = 0
    free_at_s: float = 0.0
    capacity_tph: float | None = None

    def __post_init__(self) -> None:
        where = _station(self, "destination")
        _duration(self.dump_s, f"{where} dump_s", positive=True)
        _rate(self.capacity_tph, f"{where} capacity_tph")


@dataclass(frozen=True)
class FreeTruck:
    """A truck that needs work: where it is (a named place) and its place in the fleet order.

    ``index`` (0 to ``FleetView.trucks`` - 1) is what the fixed-group policy
    splits the fleet by.
    """

    truck_id: str
    at: str
    index: int

    def __post_init__(self) -> None:
        if not self.truck_id:
            raise BadView("a truck needs an id", field="truck_id")
        if not self.at:
            raise BadView(f"truck {self.truck_id!r} is nowhere (empty place name)", field="at")
        _count(self.index, f"truck {self.truck_id!r} index")


@dataclass(frozen=True)
class Choice:
    """Where a freed truck goes: the shovel to load at, then the destination to dump at."""

    shovel: str
    destination: str


@dataclass(frozen=True)
class FleetView:
    """The fleet's state as policies read it: the clock, the places, the roads, the trucks.

    Parameters
    ----------
    now_s : the time of the decision.
    shovels, destinations : views by name (the key must be the view's ``name``).
    travel_s : seconds between named places, ``(from, to)``; direction matters (a
        loaded haul uphill is slower than the empty return). A mapping is checked
        here for every shovel's paths both ways; a function is checked when called.
    payload_t : tonnes a truck carries (one truck class).
    trucks : trucks in the fleet (the plan's fleet bound; fixed-group's split).

    Notes
    -----
    The mappings are copied into read-only ones, so a view cannot change under
    a policy. One truck class only: ``payload_t`` and the travel times are the
    same for every truck.
    """

    now_s: float
    shovels: Mapping[str, ShovelView]
    destinations: Mapping[str, DestinationView]
    travel_s: TravelTimes
    payload_t: float
    trucks: int

    def __post_init__(self) -> None:
        _duration(self.now_s, "now_s")
        _duration(self.payload_t, "payload_t", positive=True)
        _count(self.trucks, "trucks")
        if self.trucks < 1:
            raise BadView("the fleet needs at least one truck", field="trucks")
        object.__setattr__(self, "shovels", MappingProxyType(dict(self.shovels)))
        object.__setattr__(self, "destinations", MappingProxyType(dict(self.destinations)))
        if not self.shovels:
            raise BadView("no shovels", field="shovels")
        if not self.destinations:
            raise BadView("no destinations", field="destinations")
        for kind, views in (("shovels", self.shovels), ("destinations", self.destinations)):
            for key, view in views.items():
                if key != view.name:
                    raise BadView(f"{kind}[{key!r}] holds {view.name!r}", field=kind)
        both = sorted(set(self.shovels) & set(self.destinations))
        if both:
            raise BadView(f"a place is both a shovel and a destination: {both}")
        for shovel in self.shovels.values():
            unknown = [d for d in shovel.destinations if d not in self.destinations]
            if unknown:
                raise BadView(f"shovel {shovel.name!r} sends to unknown destinations {unknown}; "
                              f"known: {sorted(self.destinations)}", field="destinations")
        if isinstance(self.travel_s, Mapping):
            object.__setattr__(self, "travel_s", MappingProxyType(dict(self.travel_s)))
            for (a, b), seconds in self.travel_s.items():
                _duration(seconds, f"travel_s[{a!r}, {b!r}]")
            for s, d in self.paths():
                self.trip_s(s, d)
                self.trip_s(d, s)

    def paths(self) -> list[tuple[str, str]]:
        """Every allowed (shovel, destination) pair, sorted by name."""
        return sorted((s.name, d) for s in self.shovels.values() for d in s.destinations)

    def trip_s(self, origin: str, to: str) -> float:
        """Seconds from ``origin`` to ``to``; an unknown pair or a bad number is :class:`BadView`.

        >>> view = FleetView(now_s=0.0, shovels={"S": ShovelView("S", 120.0, destinations=("W",))},
        ...                  destinations={"W": DestinationView("W", 60.0)},
        ...                  travel_s={("S", "W"): 300.0, ("W", "S"): 240.0},
        ...                  payload_t=100.0, trucks=3)
        >>> view.trip_s("W", "S")
        240.0
        >>> view.trip_s("park", "S")
        Traceback (most recent call last):
        ...
        dispatcher.policies.view.BadView: no travel time from 'park' to 'S' (unknown place?)
        """
        travel = self.travel_s
        try:
            seconds = travel[origin, to] if isinstance(travel, Mapping) else travel(origin, to)
        except KeyError:
            raise BadView(f"no travel time from {origin!r} to {to!r} (unknown place?)",
                          field="travel_s") from None
        _duration(seconds, f"travel_s[{origin!r}, {to!r}]")
        return float(seconds)
