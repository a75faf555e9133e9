"""The traffic desk's clearances as the dashboard shows them (issue 15).

Pure functions of a truck's latest :class:`~dispatcher.protocol.Clearance` and
:class:`~dispatcher.protocol.TruckState`; :class:`~dispatcher.dashboard.DashboardState`
keeps one clearance per truck and calls them under its lock:

- :func:`replaces`: whether a clearance that came replaces the one kept;
- :func:`still_holds`: whether the kept one still applies after the truck's new state;
- :func:`is_waiting`, :func:`clearance_json`, :func:`traffic_json`: what the snapshot says.

A truck *waits* when its clearance names what it waits for (``waiting_for``) and
the truck reports itself standing (speed at most :data:`STOPPED_MPS`) on a
leg (``to_origin`` or ``hauling``): a truck still rolling up to a stop short of
a single lane is cleared to the stop, not waiting yet.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from dispatcher.protocol import Clearance, TruckState

__all__ = ["DRIVING", "STOPPED_MPS", "clearance_json", "is_waiting", "replaces",
           "still_holds", "traffic_json"]

JSON = dict[str, Any]

DRIVING = ("to_origin", "hauling")
"""The statuses of a truck on a leg, the only ones the traffic desk grants clearances to."""

STOPPED_MPS = 0.1
"""A driving truck reporting at most this speed stands (fleet_sim reports 0 when held)."""


def replaces(new: Clearance, kept: Clearance | None) -> bool:
    """Whether ``new`` replaces ``kept``: anything but an older revision of the same route.

    Within a route and revision the latest wins, even a shorter one: a dispatcher that
    does not know the route (one just restarted) clears the truck to where it stands.
    """
    return kept is None or new.route_id != kept.route_id or new.revision >= kept.revision


def still_holds(clearance: Clearance, state: TruckState) -> bool:
    """Whether ``clearance`` still applies to a truck that reports ``state``.

    It does while the truck drives a leg on the clearance's route at a revision no
    newer than the clearance's (a clearance may come before the state that names a
    new revision). A truck at a station, idle or on another route has none: the
    desk freed what it held.
    """
    return (state.status in DRIVING and state.route_id == clearance.route_id
            and (state.revision is None or state.revision <= clearance.revision))


def is_waiting(clearance: Clearance | None, state: TruckState | None) -> bool:
    """Whether the truck stands on its leg waiting for what its clearance names."""
    return (clearance is not None and clearance.waiting_for is not None
            and state is not None and state.status in DRIVING
            and state.speed_mps <= STOPPED_MPS)


def clearance_json(clearance: Clearance) -> JSON:
    """``route_id``, ``revision``, ``until_m``, ``stop`` (``[x, y, z]``), ``holds``,
    ``waiting_for`` (None: nothing) and ``deadlock`` (the trucks of a cycle of waits this
    truck is on; empty: none)."""
    c = clearance
    return {"route_id": c.route_id, "revision": c.revision, "until_m": round(c.until_m, 1),
            "stop": [round(v, 1) for v in c.stop], "holds": list(c.holds),
            "waiting_for": c.waiting_for, "deadlock": list(c.deadlock)}


def traffic_json(trucks: Iterable[tuple[Clearance | None, TruckState | None]]) -> JSON:
    """Fleet counts over ``(clearance, state)`` per truck: ``cleared`` (trucks with a
    clearance), ``waiting`` (:func:`is_waiting`), ``deadlocked`` (trucks named in some
    clearance's ``deadlock``) and ``deadlock`` (those trucks, sorted)."""
    cleared = waiting = 0
    cycle: set[str] = set()
    for clearance, state in trucks:
        if clearance is None:
            continue
        cleared += 1
        waiting += is_waiting(clearance, state)
        cycle.update(clearance.deadlock)
    return {"cleared": cleared, "waiting": waiting, "deadlocked": len(cycle),
            "deadlock": sorted(cycle)}
