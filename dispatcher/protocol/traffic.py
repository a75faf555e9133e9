"""Traffic messages: the clearance a dispatcher grants each truck (issue 15).

``mine/{site}/trucks/{id}/clearance``: a :class:`Clearance` says how far along
its current route (``route_id``, ``revision``) the truck may drive:
``until_m`` metres along the route's waypoints (3-D, as
:class:`~dispatcher.protocol.TruckState` ``distance_m`` counts them), the point
there (``stop``), what the truck holds (single lanes, junctions) and, when it
is stopped short, what it waits for. A truck without a current clearance for
the route it drives stops at the end of the last one it had; a truck that
loses the bus stops there too. Clearances only grow within a route: a
dispatcher never takes back a granted stretch. A state of a driving truck on
a route the dispatcher does not (yet) know is answered with a clearance to
where the truck stands.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from dispatcher.protocol.messages import (
    ElevationM,
    Header,
    Id,
    LengthM,
    Message,
    Revision,
    WorldM,
)

__all__ = ["MAX_HELD", "Clearance", "RouteSpan"]

MAX_HELD = 64
"""Resources one clearance names, at most."""

ResourceName = str
"""``junction:{node}``, ``single:{segment_id}`` or ``lane:{segment_id}:{+|-}``."""


class RouteSpan(BaseModel):
    """A stretch ``[from_m, to_m]`` of a route on one resource (None: a free zone or
    off-road), driven ``direction`` (+1: the way the road's points run, -1: against, 0:
    a junction or none)."""

    from_m: LengthM
    to_m: LengthM
    resource: ResourceName | None = None
    direction: Literal[-1, 0, 1] = 0


class Clearance(Message):
    """How far a truck may drive now (see the module docstring)."""

    header: Header
    truck_id: Id
    route_id: Id
    revision: Revision
    until_m: LengthM
    stop: tuple[WorldM, WorldM, ElevationM]
    holds: tuple[ResourceName, ...] = Field(default=(), max_length=MAX_HELD)
    waiting_for: ResourceName | None = None
    spans: tuple[RouteSpan, ...] = Field(default=(), max_length=MAX_HELD)
    """What the route uses from the truck's rear to ``until_m`` (so a truck, and a trace of
    it, knows which segment, lane and direction it is on)."""
    deadlock: tuple[Id, ...] = Field(default=(), max_length=MAX_HELD)
    """The trucks of a cycle of waits this truck is on, when the dispatcher sees one (a
    deadlock the rules did not prevent: a road network with a cycle); empty: none."""
    answers_seq: int | None = Field(default=None, ge=0)
    """The ``header.seq`` of the truck's TruckState this clearance answers: every state of a
    truck driving a leg the dispatcher knows is answered with its clearance, changed or
    not, after the clearances that state changed for other trucks (a simulation in
    virtual time waits for it); so is the first state after such a leg that is not
    driving (queued, idle...: the truck leaves the roads), with a clearance to where it
    is, after the clearances its leaving changed."""
