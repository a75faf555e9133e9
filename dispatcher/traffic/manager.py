"""Clearances: the stretch of its route each truck may drive now, granted so none collide.

Pure state and rules, no threads and no bus: the dispatcher (or a test) tells
the :class:`TrafficManager` each truck's route (its :class:`~dispatcher.traffic.
network.Span` s) and how far along it the truck is, calls :meth:`TrafficManager.grant`,
and sends each truck its :class:`Clearance`. A truck never drives past
``until_s``; a clearance only grows (a granted stretch is never taken back,
the truck may be on it).

The rules
---------
A truck's *claim* is ``[s - truck_length_m, until_s]`` of its route.

1. **Lanes** (each direction of a two-lane segment, and a single lane in the
   direction it is driven): on one lane, claims keep ``following_m`` between
   them, so no two clearances overlap and trucks keep the following distance.
2. **Mutexes**: a junction is held by one truck at a time; a single-lane
   segment by trucks of one direction at a time.
3. **Groups**: a run of consecutive mutex spans is granted whole, together with
   ``exit_m = truck_length_m + following_m`` of room on the lanes or zone after
   it (a group whose room runs into another mutex takes that one too), or not at
   all: the truck then stops where the group starts. So a truck that holds a
   mutex never waits: it is cleared through, to room beyond.
4. **Order**: a truck stopped at a group takes a *ticket* (the time it first
   waited, minus ``loaded_priority_s`` for a loaded truck: loaded trucks climbing
   a ramp go first); a group with a single lane goes to a truck only when no
   truck with an earlier ticket waits for that single lane, unless that truck
   waits only for space in or after its group (its mutexes are free: it would
   hold others up for nothing, and a ticket must never wait on a lane).
   Tickets are totally ordered ``(ticket, truck_id)``; junctions go to
   whoever can take them, in ticket order.

Why it cannot deadlock (on the networks it is made for)
--------------------------------------------------------
A waiting truck waits for (a) the truck ahead on its lane, (b) a mutex holder,
(c) room after a group, or (d) an earlier ticket. (b) ends by itself: a holder
is cleared through the group to room beyond and so releases every mutex of
it without needing any further grant (rule 3). (d) points at a truck waiting
for (b) or (d), never (a) or (c) (rule 4), with a strictly earlier ticket: a
chain of (d) ends in a (b). (a) and (c) point at a truck further along the route, on
the next lane of a non-backtracking walk (a route turns back only in a free
zone, where it ends). On a road network without cycles (a tree:
spiral ramps with spurs to benches, rim roads to the crusher and dumps, as
mines build them), a non-backtracking walk never returns to a lane, so every
chain of waits ends at a truck that is moving or at a route's end in a free
zone, which holds any number of trucks. Hence no cycle of waits: no deadlock.
On a network with a cycle of roads, a ring of full lanes could still lock;
:meth:`TrafficManager.deadlocked` detects a cycle of waits (tests assert none).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from dispatcher.traffic.network import Resource, Span

__all__ = ["Clearance", "TrafficManager", "TrafficRules"]


@dataclass(frozen=True)
class TrafficRules:
    """A site's traffic settings (``[traffic]``); lengths in metres, times in seconds."""

    following_m: float = 50.0
    truck_length_m: float = 15.0
    horizon_m: float = 200.0
    loaded_priority_s: float = 60.0
    junction_margin_m: float = 5.0
    """A junction's area: the widest road's half width plus this, about its node."""

    def __post_init__(self) -> None:
        for name in ("following_m", "truck_length_m", "horizon_m", "junction_margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of metres, got {v!r}")
        if not (math.isfinite(self.loaded_priority_s) and self.loaded_priority_s >= 0):
            raise ValueError(f"loaded_priority_s must be >= 0, got {self.loaded_priority_s!r}")

    @property
    def exit_m(self) -> float:
        return self.truck_length_m + self.following_m


@dataclass(frozen=True)
class Clearance:
    """How far along route ``route_key`` a truck may drive (``until_s``, metres), what it
    holds, and (when it is stopped short of its horizon) what it waits for."""

    truck_id: str
    route_key: str
    until_s: float
    holds: tuple[Resource, ...]
    waiting_for: Resource | None = None


@dataclass
class _Truck:
    truck_id: str
    route_key: str
    spans: list[Span]
    length: float
    loaded: bool
    s: float = 0.0
    until: float = 0.0
    holds: set[Resource] = field(default_factory=set)
    ticket: float | None = None
    waiting_for: tuple[Resource, ...] = ()
    space_wait: bool = False
    """Its group's mutexes are free but the space in it or after it is not (such a wait holds
    up no one else by its ticket: rule 4)."""
    blocked_by: set[str] = field(default_factory=set)


class TrafficManager:
    """Grants clearances to the trucks it is told of; see the module docstring."""

    def __init__(self, rules: TrafficRules | None = None) -> None:
        self.rules = rules or TrafficRules()
        self._trucks: dict[str, _Truck] = {}
        self._holders: dict[Resource, set[str]] = {}
        # lane -> the (truck, span) pairs of the routes on it: the claims to look at
        self._on_lane: dict[tuple[Resource, int], list[tuple[_Truck, Span]]] = {}
        self._changed: set[str] = set()  # trucks told of since the last grant
        self._clearances: dict[str, Clearance] = {}  # each truck's, as of its last extension
        self._cycle: list[str] = []  # the cycle of waits last found
        self._cycle_stale = False  # whether it must be looked for again

    # -- what the dispatcher tells it ---------------------------------------------------
    def assign(self, truck_id: str, route_key: str, spans: Sequence[Span], *,
               loaded: bool = False, at_s: float = 0.0) -> None:
        """A truck is on a route, ``at_s`` metres along it (0: at its start; more: a truck
        first heard of on the way, after a restart). Its clearance starts where it
        stands, and it holds the junctions and single lanes it stands on, whoever else
        holds them (it is there). What it held on a route before is released."""
        self.remove(truck_id)
        t = _Truck(truck_id, route_key, list(spans), self.rules.truck_length_m, loaded,
                   s=at_s, until=at_s)
        self._trucks[truck_id] = t
        self._changed.add(truck_id)
        self._cycle_stale = True
        self._clearances[truck_id] = self.clearance(truck_id)
        for span in spans:
            if span.mutex and span.s0 <= at_s and span.s1 >= at_s - t.length:
                self._take(t, span.resource)  # type: ignore[arg-type]
            lane = span.lane
            if lane is not None:
                self._on_lane.setdefault(lane, []).append((t, span))

    def remove(self, truck_id: str) -> None:
        """A truck leaves the roads (its route is done, it is withdrawn or lost)."""
        t = self._trucks.pop(truck_id, None)
        if t is not None:
            self._changed.add(truck_id)
            self._cycle_stale = True
            self._clearances.pop(truck_id, None)
            for r in list(t.holds):
                self._release(t, r)
            for lane in {lane for span in t.spans if (lane := span.lane) is not None}:
                left = [e for e in self._on_lane[lane] if e[0] is not t]
                if left:
                    self._on_lane[lane] = left
                else:
                    del self._on_lane[lane]

    def advance(self, truck_id: str, s: float) -> None:
        """The truck is ``s`` metres along its route; what its rear has passed is released.

        ``s`` beyond the clearance is an error of the truck's (it is kept at the
        clearance's end, and :class:`ValueError` says so).
        """
        t = self._trucks[truck_id]
        self._changed.add(truck_id)
        self._cycle_stale = True
        if s > t.until + 1e-6:
            t.s = max(t.s, t.until)
            raise ValueError(f"{truck_id} reports {s:.2f} m, beyond its clearance "
                             f"{t.until:.2f} m")
        t.s = max(t.s, s)
        rear = t.s - t.length
        for span in t.spans:
            if span.mutex and span.resource in t.holds and span.s1 < rear and not any(
                    o.resource == span.resource and o.s1 >= rear
                    for o in t.spans if o is not span):
                self._release(t, span.resource)

    # -- the grants ----------------------------------------------------------------------
    def grant(self, now: float) -> dict[str, Clearance]:
        """Extend every truck's clearance as far as the rules allow; the clearances.

        Only the trucks that may get more are looked at: those told of since the last
        grant (assigned, advanced), those waiting for one of them or for one removed,
        and those short of their horizon for no named reason. A truck blocked by
        others that did not move can get nothing more (a clearance only grows, so
        nothing a grant gives frees anyone), and a truck with all of its horizon
        cleared gets more only once it advances. The rest keep their clearances.
        """
        changed, self._changed = self._changed, set()
        order = sorted((t for t in self._trucks.values()
                        if t.truck_id in changed or not changed.isdisjoint(t.blocked_by)
                        or (not t.blocked_by and t.until < self._goal(t) - 1e-9)),
                       key=lambda t: self._order(t, now))
        for t in order:
            self._extend(t, now)
            self._clearances[t.truck_id] = self.clearance(t.truck_id)
        # a new cycle of waits needs a truck that now stands and waits; an old one ends
        # only when one of its trucks moves on or leaves
        self._cycle_stale = bool(self._cycle) or any(self._stopped(t) for t in order)
        return {tid: self._clearances[tid] for tid in self._trucks}

    def clearance(self, truck_id: str) -> Clearance:
        t = self._trucks[truck_id]
        return Clearance(t.truck_id, t.route_key, t.until, tuple(sorted(t.holds, key=str)),
                         t.waiting_for[0] if t.waiting_for else None)

    def trucks(self) -> Iterable[str]:
        return self._trucks.keys()

    def position(self, truck_id: str) -> float:
        """How far along its route the truck is (what it last reported), metres."""
        return self._trucks[truck_id].s

    def spans(self, truck_id: str) -> Sequence[Span]:
        """The spans of the truck's route."""
        return self._trucks[truck_id].spans

    def deadlocked(self) -> list[str]:
        """Trucks on a cycle of waits, in order; empty when there is none.

        Only a truck standing at the end of its clearance short of its route's end
        waits; it waits for everything that keeps its clearance short (all of it
        must clear), so a cycle among such trucks is a deadlock. A truck still
        driving towards its clearance's end waits for no one yet.
        """
        if self._cycle_stale:
            stopped = {t.truck_id for t in self._trucks.values() if self._stopped(t)}
            self._cycle = _find_cycle({tid: sorted(o for o in self._trucks[tid].blocked_by
                                                   if o in stopped) for tid in sorted(stopped)})
            self._cycle_stale = False
        return list(self._cycle)

    def _stopped(self, t: _Truck) -> bool:
        """Standing at the end of its clearance, short of its route's end."""
        return t.s >= t.until - 1e-6 and t.until < self._route_end(t) - 1e-6

    # -- inside --------------------------------------------------------------------------
    def _order(self, t: _Truck, now: float) -> tuple[float, str]:
        """Ticket order: the ticket, or for a truck without one, the ticket it would take now
        (so a loaded truck arriving at a single lane this round goes before an empty one
        that has waited less than ``loaded_priority_s``)."""
        if t.ticket is not None:
            return t.ticket, t.truck_id
        return now - (self.rules.loaded_priority_s if t.loaded else 0.0), t.truck_id

    def _take(self, t: _Truck, r: Resource) -> None:
        self._holders.setdefault(r, set()).add(t.truck_id)
        t.holds.add(r)

    def _release(self, t: _Truck, r: Resource) -> None:
        t.holds.discard(r)
        holders = self._holders.get(r)
        if holders is not None:
            holders.discard(t.truck_id)
            if not holders:
                del self._holders[r]

    def _route_end(self, t: _Truck) -> float:
        return t.spans[-1].s1 if t.spans else 0.0

    def _goal(self, t: _Truck) -> float:
        """How far the truck's clearance may reach now: its horizon, or its route's end."""
        return min(self._route_end(t), t.s + self.rules.horizon_m)

    def _extend(self, t: _Truck, now: float) -> None:
        goal = self._goal(t)
        t.blocked_by = set()
        t.waiting_for = ()
        while t.until < goal - 1e-9:
            k = self._span_at(t, t.until)
            span = t.spans[k]
            if not span.mutex:
                reach, on = self._lane_reach(t, span, t.until, min(span.s1, goal)), span
                if k + 1 < len(t.spans) and not t.spans[k + 1].mutex:
                    # keep the following distance to a claim just past the span's end
                    entry = max(t.until, span.s1 - self._entry_shortfall(t, t.spans[k + 1]))
                    if entry < reach:
                        reach, on = entry, t.spans[k + 1]
                if reach < min(span.s1, goal) - 1e-9:  # behind a truck on this lane (or
                    t.until = max(t.until, reach)     # the next): it waits for the lane
                    t.waiting_for = (on.resource,) if on.resource is not None else ()
                    return
                t.until = reach
                continue
            stop = self._group(t, k, now)
            if stop is None:
                return
            t.until = max(t.until, stop)
        if t.until >= goal - 1e-9:
            t.ticket = None

    def _span_at(self, t: _Truck, s: float) -> int:
        """The span that continues from ``s`` (at a boundary: the later one)."""
        for k, span in enumerate(t.spans):
            if s < span.s1 - 1e-9:
                return k
        return len(t.spans) - 1

    def _claims(self, lane: tuple[Resource, int], but: str
                ) -> list[tuple[float, float, str]]:
        """Other trucks' claims on ``lane`` as ``(from, to, truck)`` in lane positions
        (:meth:`~dispatcher.traffic.network.Span.along`)."""
        out = []
        for o, span in self._on_lane.get(lane, ()):
            if o.truck_id == but:
                continue
            lo, hi = o.s - o.length, o.until
            if span.s1 <= lo or span.s0 >= hi:
                continue  # not on this stretch, or only touching it (standing at its entry)
            out.append((span.along(max(lo, span.s0)), span.along(min(hi, span.s1)),
                        o.truck_id))
        return out

    def _lane_reach(self, t: _Truck, span: Span, s_from: float, s_to: float) -> float:
        """How far (route metres, from ``s_from`` up to ``s_to``) ``t`` may claim on
        ``span``'s lane keeping ``following_m`` to every other claim on it, both along
        the lane's centreline and along ``t``'s own route (which cuts its bends)."""
        lane = span.lane
        if lane is None:
            return s_to
        f = self.rules.following_m
        a_from = span.along(s_from)
        limit, nearest = s_to, None
        for lo, hi, other in self._claims(lane, t.truck_id):
            if hi < a_from - f:
                continue  # well behind
            if lo < a_from + f - 1e-9 and hi > a_from - f:
                t.blocked_by.add(other)
                return s_from  # too close already: no more
            if lo > span.at_a[-1] + f:
                continue  # beyond the span and the following distance
            reach = min(span.route_at(lo - f),
                        span.route_at(lo) - f if lo <= span.at_a[-1] else s_to)
            if reach < limit:
                limit, nearest = reach, other
        if limit >= s_to - 1e-9:
            return s_to
        assert nearest is not None
        t.blocked_by.add(nearest)
        return max(s_from, limit)

    def _entry_shortfall(self, t: _Truck, span: Span) -> float:
        """How much closer than ``following_m`` to ``span``'s start another truck's claim on
        its lane is (0: none is)."""
        lane = span.lane
        if lane is None or not span.at_a:
            return 0.0
        entry = span.at_a[0]
        short = 0.0
        for lo, hi, other in self._claims(lane, t.truck_id):
            if hi >= entry and lo - entry < self.rules.following_m:
                short = max(short, self.rules.following_m - max(0.0, lo - entry))
                t.blocked_by.add(other)
        return short

    def _group(self, t: _Truck, k: int, now: float) -> float | None:
        """Grant the mutex group starting at span ``k`` with room after it: the new end of
        the clearance, or None (``t`` waits, with a ticket)."""
        spans = t.spans
        end = self._route_end(t)
        mutexes: list[Span] = []
        j = k
        while True:
            while j < len(spans) and spans[j].mutex:
                mutexes.append(spans[j])
                j += 1
            group_end = spans[j - 1].s1
            room_to = min(end, group_end + self.rules.exit_m)
            # the room after the group: lanes and zones up to room_to, or another mutex
            m = j
            while m < len(spans) and spans[m].s0 < room_to - 1e-9 and not spans[m].mutex:
                m += 1
            if m < len(spans) and spans[m].s0 < room_to - 1e-9:
                j = m  # the room runs into another mutex: it joins the group
                continue
            break
        wanted: tuple[Resource, ...] = tuple(dict.fromkeys(
            sp.resource for sp in mutexes if sp.resource is not None))
        singles = {r for r in wanted if r[0] == "single"}
        blockers = self._mutex_blockers(t, mutexes)
        mine = self._order(t, now)
        blockers |= {o.truck_id for o in self._trucks.values()
                     if o is not t and o.ticket is not None and not o.space_wait
                     and self._order(o, now) < mine and singles & set(o.waiting_for)}
        t.space_wait = False
        if not blockers:
            # the group's single lanes (after a truck of the same direction) and the room
            # after it must be free of other claims: the group is granted whole
            for sp in spans[k:]:
                if sp.s0 >= room_to - 1e-9:
                    break
                lo, hi = max(sp.s0, t.until), min(sp.s1, room_to)
                if (sp.resource is None or sp.resource[0] != "junction") and (
                        self._lane_reach(t, sp, lo, hi) < hi - 1e-9):
                    t.space_wait = True
                    blockers = set(t.blocked_by)
                    break
        if blockers:
            if t.ticket is None:
                t.ticket = now - (self.rules.loaded_priority_s if t.loaded else 0.0)
            t.waiting_for = wanted
            t.blocked_by |= blockers
            return None
        for r in wanted:
            self._take(t, r)
        t.ticket = None
        return room_to

    def _mutex_blockers(self, t: _Truck, mutexes: Sequence[Span]) -> set[str]:
        out: set[str] = set()
        for sp in mutexes:
            r = sp.resource
            assert r is not None
            for h in self._holders.get(r, ()):
                if h == t.truck_id:
                    continue
                if r[0] == "junction":
                    out.add(h)
                    continue
                o = self._trucks[h]
                if any(os.resource == r and os.direction != sp.direction for os in o.spans
                       if os.s1 >= o.s - o.length):
                    out.add(h)  # a single lane held the other way
        return out


def _find_cycle(waits: dict[str, list[str]]) -> list[str]:
    """A cycle of the directed graph ``waits`` (node -> nodes it waits for), in order; empty
    when there is none. A depth-first search without recursion (this runs on every grant:
    about ten times faster than building a networkx graph for it)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in waits:
        if root in state:
            continue
        state[root] = 1
        path, stack = [root], [iter(waits[root])]
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(waits.get(nxt, ())))
    return []
