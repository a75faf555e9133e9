"""This dispatcher's leases in the store, renewed on a thread of their own.

Each round (every ``ttl_s / 4``, or at once when :meth:`LeaseKeeper.wake` is
called: a dispatcher's liveliness token went), the keeper

1. gives up the trucks the task book let go (:meth:`LeaseKeeper.give_up`);
2. renews its member lease ``dispatcher:<id>`` and its truck leases; if the
   member lease was lost (expired: a pause, a cut from the store) it holds
   nothing from then on and joins again, as after a restart;
3. reads every lease: the live members, and who holds each truck;
4. takes the trucks it prefers that no live member holds
   (:func:`~dispatcher.service.ownership.trucks_to_take`);
5. claims the open tasks on the trucks it took, and those on no truck of
   members whose leases expired (after a join, its own too: that fences an
   older process of the same id);
6. posts a :class:`LeaseView` for the control thread.

The lease decides; liveliness only makes the next round come sooner, and
counts a dispatcher the store does not know at all (one with a store of its
own: trucks are then shared with it by preference alone, as without a store,
and its tasks are not this store's to claim). A
keeper whose store cannot be reached for ``ttl_s`` posts a view in which it
holds nothing (so the book stops publishing for its trucks) and joins again
once the store answers.

Caveats: a dispatcher's member row stays in the store after it leaves (an
expired row: its id is "departed" until a process with that id joins again).
Two live processes with one dispatcher id are one member to the store (the
second takes the first's leases as its own): give each its own
``--dispatcher-id``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass

from dispatcher.service.ownership import truck_owner, trucks_to_take
from dispatcher.store import StoredTask, StoreError, TaskStore

__all__ = ["LeaseKeeper", "LeaseView", "member_lease", "truck_lease"]

log = logging.getLogger(__name__)

_MEMBER, _TRUCK = "dispatcher:", "truck:"


def member_lease(dispatcher_id: str) -> str:
    return _MEMBER + dispatcher_id


def truck_lease(truck_id: str) -> str:
    return _TRUCK + truck_id


@dataclass(frozen=True)
class LeaseView:
    """One round's outcome, for the task book.

    ``live``: the dispatchers whose member leases are live (this one included
    when it is a member); ``holders``: each truck held by a live member and by
    whom; ``mine``: the trucks this dispatcher holds; ``claimed``: the tasks
    it claimed this round, as stored after the claim; ``joined``: this round
    (re)joined, so whatever the book held before is not its own any more.
    """

    live: frozenset[str]
    holders: Mapping[str, str]
    mine: frozenset[str]
    claimed: tuple[StoredTask, ...] = ()
    joined: bool = False


class LeaseKeeper:
    """Holds this dispatcher's leases in ``store``; posts a :class:`LeaseView` each round.

    The constructor only stores what it is given; :meth:`start` runs the first
    round on the caller's thread (so a dispatcher serves only once it is a
    member and holds its trucks), then starts the thread. :meth:`stop` gives
    every lease up, so survivors take over at their next round.
    """

    def __init__(self, store: TaskStore, dispatcher_id: str, fleet: Iterable[str], *,
                 ttl_s: float, post: Callable[[LeaseView], None]) -> None:
        self.store = store
        self.me = dispatcher_id
        self.fleet = tuple(fleet)
        self.ttl_s = ttl_s
        self.interval_s = ttl_s / 4
        self.post = post
        self._mine: set[str] = set()
        self._joined = False
        self._last_renewal = 0.0  # time.monotonic() of the last renewal (or join)
        self._giving: set[str] = set()
        self._tokens: set[str] = set()  # dispatchers whose liveliness tokens are seen
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Join (the first round, here; StoreError if the store refuses), then renew on a thread."""
        self.post(self.round())
        self._thread = threading.Thread(target=self._loop, name="dispatch-leases", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop renewing and give every lease up (best effort: they expire anyway)."""
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.ttl_s)
        if self._joined:
            try:
                self.store.release_leases(self.me, [member_lease(self.me),
                                                    *map(truck_lease, self._mine)])
            except StoreError as exc:
                log.warning("dispatcher %s: leases not given up (they expire in %.0f s): %s",
                            self.me, self.ttl_s, exc)
        self._joined, self._mine = False, set()

    def wake(self) -> None:
        """Run the next round now (any thread)."""
        self._wake.set()

    def note_alive(self, dispatcher_id: str, alive: bool) -> None:
        """A dispatcher's liveliness token came or went (any thread); the next round is now."""
        with self._lock:
            (self._tokens.add if alive else self._tokens.discard)(dispatcher_id)
        self._wake.set()

    def give_up(self, trucks: Collection[str]) -> None:
        """Release these trucks' leases at the next round (any thread; the book has
        stopped giving them work)."""
        with self._lock:
            self._giving.update(trucks)
        self._wake.set()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            self._wake.wait(self.interval_s)
            self._wake.clear()
            if self._stopping.is_set():
                return
            view: LeaseView | None
            try:
                view = self.round()
            except StoreError as exc:
                view = self._unreachable(exc)
            if view is not None:
                self.post(view)

    def _unreachable(self, exc: StoreError) -> LeaseView | None:
        """The store failed a round: past ``ttl_s`` since the last renewal, hold nothing."""
        log.warning("dispatcher %s: leases not renewed: %s", self.me, exc)
        if not self._joined or time.monotonic() - self._last_renewal < self.ttl_s:
            return None
        log.warning("dispatcher %s: no renewal for %.0f s: its leases have expired; it stops "
                    "giving work and joins again once the store answers", self.me, self.ttl_s)
        self._joined, self._mine = False, set()
        return LeaseView(live=frozenset(), holders={}, mine=frozenset())

    # -- one round ----------------------------------------------------------------------------
    def round(self) -> LeaseView:
        """Renew, read, take and claim (see the module); StoreError if the store fails."""
        with self._lock:
            giving, self._giving = self._giving & self._mine, set()
        if giving:
            self.store.release_leases(self.me, [truck_lease(t) for t in giving])
            self._mine -= giving
        joined = False
        if self._joined:
            renewed = self.store.renew_leases(
                self.me, [member_lease(self.me), *map(truck_lease, self._mine)], self.ttl_s)
            if member_lease(self.me) in renewed:
                self._last_renewal = time.monotonic()
                lost = {t for t in self._mine if truck_lease(t) not in renewed}
                if lost:
                    log.warning("dispatcher %s lost the leases of %s", self.me, sorted(lost))
                self._mine -= lost
            else:
                log.warning("dispatcher %s: its member lease expired; it joins again", self.me)
                self._joined, self._mine = False, set()
        if not self._joined:
            # the member lease's holder is this id, so it is always this one's to take
            self.store.acquire_leases(self.me, [member_lease(self.me)], self.ttl_s)
            self._joined, joined, self._last_renewal = True, True, time.monotonic()
        leases = self.store.leases()
        members = {x.name[len(_MEMBER):]: x.live for x in leases if x.name.startswith(_MEMBER)}
        with self._lock:
            strangers = self._tokens - members.keys()  # alive, with a store of their own
        live = {d for d, up in members.items() if up} | strangers | {self.me}
        departed = {d for d, up in members.items() if not up} - live
        holders = {x.name[len(_TRUCK):]: x.holder for x in leases
                   if x.name.startswith(_TRUCK) and x.live and x.holder in live}
        for t in self._mine:
            holders[t] = self.me
        for t in self.fleet:  # a stranger's trucks are its by preference (its own store)
            if t not in holders and (p := truck_owner(t, live)) in strangers:
                holders[t] = p
        want = trucks_to_take(self.me, self.fleet, live, holders)
        got = {name[len(_TRUCK):] for name in self.store.acquire_leases(
            self.me, [truck_lease(t) for t in sorted(want)], self.ttl_s)}
        if got:
            log.info("dispatcher %s took the leases of %s", self.me, sorted(got))
        self._mine |= got
        holders.update({t: self.me for t in got})
        claim_from = departed | {self.me} if joined else departed
        claim_on = self._mine if joined else got
        claimed = (self.store.claim_tasks(self.me, trucks=sorted(claim_on),
                                          departed=sorted(claim_from))
                   if claim_on or claim_from else [])
        if claimed:
            log.info("dispatcher %s claimed %d open tasks: %s", self.me, len(claimed),
                     ", ".join(t.task.task_id for t in claimed[:10]))
        return LeaseView(live=frozenset(live), holders=holders, mine=frozenset(self._mine),
                         claimed=tuple(claimed), joined=joined)
