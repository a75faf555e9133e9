"""Which alive dispatcher handles a truck or a task: pure functions of the ids.

With several dispatchers on one site (docs/DISPATCHER.md, "Multiple
dispatchers"), each truck has one owner: the alive dispatcher at index
``crc32(truck_id) % n`` of the sorted alive ids. A task naming a truck goes
to that truck's owner; any other task message (unnamed, undecodable, naming
an unknown truck) to the dispatcher at index ``crc32(task_id) % m`` of the
sorted alive ids that own at least one truck of the fleet (all of them when
none does), so an unnamed task waits for trucks its own handler owns.

Notes
-----
Every dispatcher computes the same answer from the same alive set. While a
membership change is still reaching some of them, two may each think they own
a truck for a few milliseconds (documented in docs/DISPATCHER.md).

>>> truck_owner("truck-1", ["d1"])
'd1'
>>> truck_owner("truck-1", ["d2", "d1"]) == truck_owner("truck-1", ["d1", "d2"])
True
"""

from __future__ import annotations

import zlib
from collections.abc import Collection, Iterable

__all__ = ["task_owner", "truck_owner"]


def truck_owner(truck_id: str, alive: Iterable[str]) -> str:
    """The dispatcher owning ``truck_id`` among the ``alive`` ones (at least one)."""
    ids = sorted(alive)
    if not ids:
        raise ValueError("no dispatcher is alive")
    return ids[zlib.crc32(truck_id.encode()) % len(ids)]


def task_owner(key_id: str, task_truck: str | None, fleet: Collection[str],
               alive: Collection[str]) -> str:
    """The dispatcher handling the task message on key ``.../tasks/<key_id>``.

    ``task_truck`` is the truck the decoded task names (None: unnamed or not
    decodable); ``fleet`` the site's truck ids.
    """
    if task_truck is not None and task_truck in fleet:
        return truck_owner(task_truck, alive)
    owners = sorted({truck_owner(t, alive) for t in fleet}) or sorted(alive)
    return owners[zlib.crc32(key_id.encode()) % len(owners)]
