"""Terrain versions in the service: the current one, the older ones live routes name, swaps.

:class:`TerrainVersions` is owned by the control thread; any thread may read
:attr:`TerrainVersions.current` (one attribute read: a terrain is immutable).
:func:`swap_in` applies a :class:`~dispatcher.protocol.TerrainUpdate`: a new
version for the pool, the route cache carried over or dropped, and the mask
of cells whose routes must be planned again (:func:`touching`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dispatcher.pool import PlannerPool
from dispatcher.protocol import TerrainUpdate
from dispatcher.route_cache import RouteCache
from dispatcher.terrain_edit import apply_update
from planner.terrain import Cell, Terrain

__all__ = ["Swap", "TerrainVersions", "crosses", "swap_in", "touching"]

log = logging.getLogger(__name__)


class TerrainVersions:
    """The current terrain and the older versions that live routes still name."""

    def __init__(self, terrain: Terrain) -> None:
        self.current = terrain
        self._held: dict[str, Terrain] = {terrain.version: terrain}

    def hold(self, terrain: Terrain) -> None:
        """Keep ``terrain`` while some route names it."""
        self._held.setdefault(terrain.version, terrain)

    def release(self, used: Iterable[str]) -> None:
        """Forget every version but the current one and those in ``used``."""
        keep = {self.current.version, *used}
        for version in [v for v in self._held if v not in keep]:
            del self._held[version]

    @property
    def held(self) -> tuple[str, ...]:
        return tuple(self._held)


@dataclass(frozen=True, eq=False)
class Swap:
    """What a terrain update did: the two versions and the cells whose routes it touches."""

    update: TerrainUpdate
    old: Terrain
    new: Terrain
    touched: NDArray[np.bool_]
    changed_cells: int
    cache_kept: int
    cache_dropped: int


def swap_in(versions: TerrainVersions, update: TerrainUpdate, pool: PlannerPool,
            cache: RouteCache) -> Swap | None:
    """Apply ``update`` to the current terrain; None when it changes no cell.

    The pool gets the new version before the service does, so a job resolved
    on the new version is never refused. After an update that only blocks
    cells, cached routes clear of the change carry over to the new version
    (still legal, still optimal: nothing got cheaper); after any other update
    the old version's entries are dropped (an opened cell may give a better
    route anywhere).

    Raises
    ------
    planner.errors.OutOfBounds, dispatcher.errors.BadRequest
        From :func:`~dispatcher.terrain_edit.apply_update`; nothing changed.
    """
    old = versions.current
    edit = apply_update(old, update)
    if not edit.changed.any():
        return None
    pool.set_terrain(edit.terrain)
    versions.current = edit.terrain
    versions.hold(edit.terrain)
    touched = touching(edit.changed)
    if all(op.op == "block" for op in update.ops):
        kept, dropped = cache.carry_over(old.version, edit.terrain.version, touched)
    else:
        kept, dropped = 0, cache.drop_version(old.version)
    log.info("terrain update %s: %s -> %s, %d cells changed; cached routes: %d kept, "
             "%d dropped", update.update_id, old.version, edit.terrain.version,
             int(edit.changed.sum()), kept, dropped)
    return Swap(update, old, edit.terrain, touched, int(edit.changed.sum()), kept, dropped)


def touching(changed: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Changed cells and their 8 neighbours: a diagonal move past a changed corner is affected.

    >>> m = np.zeros((3, 4), bool); m[0, 0] = True
    >>> touching(m).astype(int)
    array([[1, 1, 0, 0],
           [1, 1, 0, 0],
           [0, 0, 0, 0]])
    """
    out = changed.copy()
    out[1:, :] |= changed[:-1, :]
    out[:-1, :] |= changed[1:, :]
    out2 = out.copy()
    out2[:, 1:] |= out[:, :-1]
    out2[:, :-1] |= out[:, 1:]
    return out2


def crosses(cells: Sequence[Cell], touched: NDArray[np.bool_]) -> bool:
    """Whether a route through ``cells`` (``(col, row)`` pairs) passes a touched cell."""
    at = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    return bool(touched[at[:, 1], at[:, 0]].any())
