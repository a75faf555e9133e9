"""Terrain versions in the service: the current one, the older ones live routes name, swaps.

:class:`TerrainVersions` is owned by the control thread; any thread may read
:attr:`TerrainVersions.current` (one attribute read: a terrain is immutable).
:class:`TerrainWorker` applies :class:`~dispatcher.protocol.TerrainUpdate`
messages on its own thread, in the store log's order: a new version for the
pool, then a :class:`Swap` for the control thread, which installs it (:func:`install`:
the route cache carried over or dropped) and plans again the routes that
cross the mask of touched cells (:func:`touching`).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dispatcher.errors import Unavailable, to_error
from dispatcher.pool import PlannerPool
from dispatcher.protocol import Error, TerrainUpdate, decode
from dispatcher.route_cache import RouteCache
from dispatcher.store import StoreError, TaskStore, terrain_digest
from dispatcher.terrain_edit import TerrainEdit, apply_update
from planner.terrain import Cell, Terrain

__all__ = ["Swap", "TerrainVersions", "TerrainWorker", "crosses", "install", "touching"]

_DIGESTS_KEPT = 10_000
"""Applied updates remembered, to apply a repeated message once (bounded)."""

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


def install(versions: TerrainVersions, swap: Swap, cache: RouteCache) -> None:
    """Make ``swap.new`` the service's current version (control thread; the pool has it).

    After an update that only blocks cells, cached routes clear of the change
    carry over to the new version (still legal, still optimal: nothing got
    cheaper); after any other update the old version's entries are dropped (an
    opened cell may give a better route anywhere).
    """
    versions.current = swap.new
    versions.hold(swap.new)
    if all(op.op == "block" for op in swap.update.ops):
        kept, dropped = cache.carry_over(swap.old.version, swap.new.version, swap.touched)
    else:
        kept, dropped = 0, cache.drop_version(swap.old.version)
    log.info("terrain update %s: %s -> %s, %d cells changed; cached routes: %d kept, "
             "%d dropped", swap.update.update_id, swap.old.version, swap.new.version,
             swap.changed_cells, kept, dropped)


class TerrainWorker:
    """Applies terrain updates in one order, on a thread of its own.

    Updates from the bus (:meth:`submit`) are decoded and rasterised here, never
    on the control thread. With a store, the edit log is the order: an update
    is logged (:meth:`~dispatcher.store.TaskStore.add_terrain_update`) before
    anything is planned on it; when another dispatcher logged other edits first,
    those are applied first, in the log's order, and this one on top. Every
    ``poll_s`` the log is read for edits this dispatcher has not seen (a late
    joiner, a lost message). Each new version goes to the pool first, then to
    the control thread as a :class:`Swap` (``post``).

    An update already applied (the same message: :func:`~dispatcher.store.terrain_digest`)
    is not applied again. Errors are counted (``count(code)``), never raised. What
    became of an update that made no new version is told to ``told(update,
    outcome, error)`` (``unchanged``, ``repeat``, or ``failed`` with the error), on
    this worker's thread; a new version is told by the :class:`Swap`.

    Caveat: between one dispatcher logging an edit and another applying it (the
    bus's latency; at most ``poll_s`` if its message was lost) the second still
    answers on the version before.
    """

    RETRIES = 8  # appends lost to other dispatchers' edits, in a row, before giving up

    def __init__(self, terrain: Terrain, pool: PlannerPool, store: TaskStore | None, *,
                 post: Callable[[Swap], None], count: Callable[[str], None],
                 told: Callable[[TerrainUpdate, str, Error | None], None] | None = None,
                 poll_s: float = 1.0) -> None:
        self.latest = terrain  # the newest version computed (this worker's thread)
        self.pool = pool
        self.store = store
        self.post = post
        self.count = count
        self.told = told or (lambda update, outcome, error: None)
        self.poll_s = poll_s
        self.seq = 0  # the last log entry applied
        self._applied: OrderedDict[str, None] = OrderedDict()  # digests, newest last
        self._inbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def replay(self) -> list[Swap]:
        """Apply the whole stored log now (start: before the thread, before any request).

        Raises StoreError when the log does not fit the site's terrain.
        """
        return self._catch_up()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="dispatch-terrain", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._inbox.put(None)
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def submit(self, key: str, payload: bytes) -> None:
        """An update from the bus (any thread)."""
        self._inbox.put(payload)

    def _loop(self) -> None:
        while True:
            try:
                payload = self._inbox.get(timeout=self.poll_s if self.store else None)
            except queue.Empty:
                payload = b""
            if payload is None:
                return
            update: TerrainUpdate | None = None
            try:
                update = decode(TerrainUpdate, payload) if payload else None
                for swap in self._apply(update) if update else self._catch_up():
                    self.post(swap)
            except Exception as exc:
                error = to_error(exc, context="terrain update")
                self.count(error.code.value)
                if update is not None:
                    self.told(update, "failed", error)

    def _apply(self, update: TerrainUpdate) -> list[Swap]:
        digest = terrain_digest(update)
        swaps = self._catch_up()
        if digest in self._applied:
            self.count("repeat")
            if not any(terrain_digest(s.update) == digest for s in swaps):
                self.told(update, "repeat", None)  # (else its swap tells it: just caught up)
            return swaps
        for _ in range(self.RETRIES):
            edit = apply_update(self.latest, update)
            if not edit.changed.any():
                self.count("unchanged")
                self.told(update, "unchanged", None)
                return swaps
            seq = (self.store.add_terrain_update(update, self.latest.version,
                                                 edit.terrain.version)
                   if self.store is not None else self.seq)
            if seq is None:  # another dispatcher's edits came first: those, then this one
                swaps += self._catch_up()
                if digest in self._applied:  # another logged it first: its swap tells it
                    return swaps
                continue
            if seq > self.seq + 1:  # logged by another dispatcher after edits not seen yet
                swaps += self._catch_up()
                return swaps
            swaps.append(self._advance(update, edit, digest, seq))
            self.count("applied")
            return swaps
        raise Unavailable(f"terrain update {update.update_id}: other dispatchers' edits came "
                          f"first {self.RETRIES} times in a row; send it again")

    def _catch_up(self) -> list[Swap]:
        """Apply the log's entries after :attr:`seq`, in order."""
        if self.store is None:
            return []
        swaps = []
        for entry in self.store.terrain_updates(after_seq=self.seq):
            if entry.version_before != self.latest.version:
                raise StoreError(f"terrain edit {entry.seq} was made on version "
                                 f"{entry.version_before}, this dispatcher is at "
                                 f"{self.latest.version}: the store belongs to another site "
                                 f"or terrain")
            edit = apply_update(self.latest, entry.update)
            if edit.terrain.version != entry.version_after:
                raise StoreError(f"terrain edit {entry.seq} gave version "
                                 f"{edit.terrain.version}, the store says {entry.version_after}")
            swaps.append(self._advance(entry.update, edit, entry.digest, entry.seq))
        return swaps

    def _advance(self, update: TerrainUpdate, edit: TerrainEdit, digest: str,
                 seq: int) -> Swap:
        """The new version to the pool (first: a job resolved on it is never refused)."""
        old, self.latest, self.seq = self.latest, edit.terrain, seq
        self.pool.set_terrain(edit.terrain)
        self._applied[digest] = None
        while len(self._applied) > _DIGESTS_KEPT:
            self._applied.popitem(last=False)
        return Swap(update, old, edit.terrain, touching(edit.changed), edit.n_changed)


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
