"""Which dispatcher handles a truck or a task: pure functions of the ids and the holders.

With several dispatchers on one site (docs/DISPATCHER.md, "Multiple
dispatchers"), each truck has one *preferred* owner: the live dispatcher at
index ``crc32(truck_id) % n`` of the sorted live ids (:func:`truck_owner`).

- Without a store, the preferred owner is the owner (``holders`` is
  :func:`hash_holders` of the dispatchers whose liveliness tokens are seen).
- With a store, a truck is owned through its lease (:mod:`dispatcher.service.leases`):
  a dispatcher takes the leases of the trucks it prefers that no live one
  holds (:func:`trucks_to_take`), and gives up a truck another live one
  prefers once the truck is free (:func:`trucks_to_give`), so ownership
  moves only between tasks and never two dispatchers hold one truck.

A task naming a truck goes to that truck's holder (its preferred owner when
nobody holds it); any other task message (unnamed, undecodable, naming an
unknown truck) to the dispatcher at index ``crc32(task_id) % m`` of the sorted
live ids that hold at least one truck (all of them when none does), so an
unnamed task waits for trucks its own handler owns.

Notes
-----
Every dispatcher computes the same answer from the same view. While a
membership change is still reaching some of them, a task message may be taken
by two (the store's atomic insert then lets one have it) or by none (mine
control sends it again).

>>> truck_owner("truck-1", ["d1"])
'd1'
>>> truck_owner("truck-1", ["d2", "d1"]) == truck_owner("truck-1", ["d1", "d2"])
True
>>> sorted(trucks_to_take("d2", ["a", "b"], live=["d1", "d2"], holders={"a": "d1"}))
['b']
"""

from __future__ import annotations

import zlib
from collections.abc import Collection, Iterable, Mapping

__all__ = ["hash_holders", "task_owner", "truck_owner", "trucks_to_give", "trucks_to_take"]


def truck_owner(truck_id: str, alive: Iterable[str]) -> str:
    """The dispatcher preferred for ``truck_id`` among the ``alive`` ones (at least one)."""
    ids = sorted(alive)
    if not ids:
        raise ValueError("no dispatcher is alive")
    return ids[zlib.crc32(truck_id.encode()) % len(ids)]


def hash_holders(fleet: Iterable[str], alive: Collection[str]) -> dict[str, str]:
    """Each truck's preferred owner: who holds it when there are no leases."""
    return {t: truck_owner(t, alive) for t in fleet}


def task_owner(key_id: str, task_truck: str | None, fleet: Collection[str],
               alive: Collection[str], holders: Mapping[str, str] | None = None) -> str:
    """The dispatcher handling the task message on key ``.../tasks/<key_id>``.

    ``task_truck`` is the truck the decoded task names (None: unnamed or not
    decodable); ``fleet`` the site's truck ids; ``holders`` each held truck's
    holder among ``alive`` (default: :func:`hash_holders`).
    """
    if holders is None:
        holders = hash_holders(fleet, alive)
    if task_truck is not None and task_truck in fleet:
        return holders.get(task_truck) or truck_owner(task_truck, alive)
    owners = sorted({h for h in holders.values() if h in alive}) or sorted(alive)
    return owners[zlib.crc32(key_id.encode()) % len(owners)]


def trucks_to_take(me: str, fleet: Iterable[str], live: Collection[str],
                   holders: Mapping[str, str]) -> set[str]:
    """Trucks ``me`` should take the leases of: preferred for it, held by no live dispatcher."""
    return {t for t in fleet
            if truck_owner(t, live) == me and holders.get(t) not in live}


def trucks_to_give(me: str, mine: Iterable[str], live: Collection[str],
                   busy: Collection[str]) -> set[str]:
    """Trucks ``me`` holds that another live dispatcher prefers and that are not ``busy``."""
    return {t for t in mine if t not in busy and truck_owner(t, live) != me}
