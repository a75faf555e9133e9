"""Who the other dispatchers are and which trucks this one holds, as it knows it now.

Owned by the control thread. Two ways to know (:mod:`dispatcher.service.ownership`):

- without a store, from the liveliness tokens: a truck is its preferred
  owner's (:meth:`Peers.on_alive`);
- with a store, from the lease keeper's views (:meth:`Peers.on_view`): a
  truck is its lease holder's, and this dispatcher holds nothing before its
  first view.

Route requests hold no state, so they are split by the liveliness tokens
alone (a dead dispatcher's token goes in milliseconds; its lease takes
seconds): :meth:`Peers.answers_request`, read on the transport's thread.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Collection, Mapping

from dispatcher.service.leases import LeaseView
from dispatcher.service.ownership import task_owner, truck_owner, trucks_to_give

__all__ = ["Peers"]

log = logging.getLogger(__name__)


class Peers:
    """Membership and truck ownership for one dispatcher (``leased``: through the store)."""

    def __init__(self, me: str, fleet: Collection[str], *, leased: bool) -> None:
        self.me = me
        self.fleet = fleet
        self.leased = leased
        self.alive: set[str] = {me}  # dispatchers whose liveliness tokens are seen
        self._answering: tuple[str, ...] = (me,)  # sorted alive: swapped whole (any thread)
        self.live: frozenset[str] = frozenset()  # members by their leases (leased only)
        self.holders: Mapping[str, str] = {}  # truck -> live holder (leased only)
        self.mine: set[str] = set()  # trucks whose leases this one holds (leased only)

    @property
    def members(self) -> Collection[str]:
        """The dispatchers sharing the site's work (this one at least)."""
        return (self.live or {self.me}) if self.leased else self.alive

    def owns_truck(self, truck_id: str) -> bool:
        if self.leased:
            return truck_id in self.mine
        return truck_owner(truck_id, self.alive) == self.me

    def handles_task(self, key_id: str, task_truck: str | None) -> bool:
        """Whether this dispatcher takes the task message on ``.../tasks/<key_id>``."""
        holders = self.holders if self.leased else None
        return task_owner(key_id, task_truck, self.fleet, self.members, holders) == self.me

    @property
    def alive_count(self) -> int:
        """Dispatchers seen alive, this one included (any thread)."""
        return len(self._answering)

    def answers_request(self, key: bytes) -> bool:
        """Whether this dispatcher answers the route request with this key (its request
        id, or its bytes when it has none): ``crc32(key) % n`` of the sorted alive ids.

        Any thread. While a token is still reaching some dispatchers, a request may
        be answered twice (the client keeps the first) or not at all (the get ends
        at once with no reply: the client asks again).
        """
        ids = self._answering
        return ids[zlib.crc32(key) % len(ids)] == self.me

    def on_alive(self, other: str, alive: bool) -> bool:
        """A liveliness token came or went; whether the set changed."""
        before = set(self.alive)
        if alive:
            self.alive.add(other)
        elif other != self.me:
            self.alive.discard(other)
        self._answering = tuple(sorted(self.alive))
        return self.alive != before

    def on_view(self, view: LeaseView) -> set[str]:
        """Take a lease keeper's view; the trucks this dispatcher held and holds no more."""
        lost = self.mine - view.mine
        self.live, self.holders, self.mine = view.live, view.holders, set(view.mine)
        return lost

    def give(self, busy: Collection[str]) -> set[str]:
        """The held trucks to give up now (another live member prefers them and they are
        not ``busy``); they are no longer this dispatcher's from this call on."""
        if not self.leased:
            return set()
        given = trucks_to_give(self.me, self.mine, self.live, busy)
        self.mine -= given
        return given
