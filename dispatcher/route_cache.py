"""A thread-safe LRU cache of planned routes, keyed by what determines the route.

The key is ``(terrain version, start cell, goal cell, profile, options)``
(:meth:`RouteCache.key`). A repeat of a request is answered without a search.
After a terrain update that only blocks cells, :meth:`RouteCache.carry_over`
moves the routes clear of the change to the new version and drops the rest
(:meth:`RouteCache.drop_crossing` does the dropping); after any other update
:meth:`RouteCache.drop_version` drops every entry of the old version.

Notes
-----
The options part of the key holds only what changes the route:
``algorithm``, the *effective* alpha and heuristic (so ``alpha=None`` and
``alpha="dynamic"`` for ``improved`` share entries), ``connectivity`` and
``balance``. The budget (``max_expansions``, ``max_time_s``) is left out: a
search that finished found the same route whatever its budget, and a search
that ran out is never cached.

The profile part is the profile's name when a name is given. That is exact
for a site's fixed profiles; pass the :class:`~planner.vehicle.VehicleProfile`
itself when one name may stand for different parameters (the cached result's
``eta_s`` depends on the mass and power).

Dropping uses a tile index: each entry is listed under the 16 x 16
cell tiles its route passes through, so a change touches only the entries of
the changed tiles, and those are then checked cell by cell against the mask.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from planner.search import PlanOptions, PlanResult
from planner.terrain import Cell
from planner.vehicle import VehicleProfile

__all__ = ["CacheKey", "RouteCache"]

OptionsKey = tuple[str, float | str, str, int, str]


class CacheKey(NamedTuple):
    """What a cached route is looked up by."""

    terrain_version: str
    start: Cell
    goal: Cell
    profile: str | VehicleProfile
    options: OptionsKey


@dataclass(eq=False)
class _Entry:
    result: PlanResult
    body: bytes | None  # the result's encoded Route part, if the caller gave it
    # the route's cells and tiles: the spatial index (None until built, see RouteCache.index)
    cols: NDArray[np.int64] | None
    rows: NDArray[np.int64] | None
    tiles: frozenset[tuple[int, int]]


BYTES_PER_CELL = 250
"""Estimated memory of a cached route per cell, beyond its encoded body (see RouteCache)."""


def _size(entry: _Entry) -> int:
    return len(entry.body or b"") + BYTES_PER_CELL * len(entry.result.path)


class RouteCache:
    """LRU cache of :class:`~planner.search.PlanResult` by :class:`CacheKey`; thread-safe.

    Parameters
    ----------
    max_entries
        Capacity; the least recently used entry goes first. ``0`` disables the
        cache (``put`` stores nothing, ``get`` always misses).
    max_bytes
        Capacity in (estimated) bytes, None for none: the least recently used
        entries go until the total fits. An entry counts its encoded body plus
        :data:`BYTES_PER_CELL` for each cell of its route (the result's cells
        and waypoints and the spatial index, measured with tracemalloc on the
        demo site: 210 + 37 bytes a cell).
    tile
        Side, in cells, of the tiles of the spatial index used by
        :meth:`drop_crossing`.

    >>> from planner import Terrain, plan
    >>> t = Terrain(np.zeros((1, 4)))
    >>> cache = RouteCache(10)
    >>> k = RouteCache.key(t.version, (0, 0), (3, 0), "loaded", PlanOptions())
    >>> cache.put(k, plan(t, (0, 0), (3, 0)))
    >>> cache.get(k).cells, cache.hits, len(cache)
    (((0, 0), (1, 0), (2, 0), (3, 0)), 1, 1)
    """

    def __init__(self, max_entries: int, *, max_bytes: int | None = None, tile: int = 16) -> None:
        if isinstance(max_entries, bool) or not isinstance(max_entries, int) or max_entries < 0:
            raise ValueError(f"max_entries must be an integer >= 0, got {max_entries!r}")
        if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1:
            raise ValueError(f"tile must be a positive integer, got {tile!r}")
        if max_bytes is not None and (isinstance(max_bytes, bool) or max_bytes < 0):
            raise ValueError(f"max_bytes must be None or an integer >= 0, got {max_bytes!r}")
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.tile = tile
        self._bytes = 0
        self._lock = threading.Lock()
        self._entries: OrderedDict[CacheKey, _Entry] = OrderedDict()
        self._by_tile: dict[tuple[int, int], set[CacheKey]] = {}
        self._by_version: dict[str, set[CacheKey]] = {}
        self._unindexed: set[CacheKey] = set()  # entries put with index=False, not yet indexed
        self._hits = 0
        self._misses = 0
        self._evictions = 0

    # -- keys ---------------------------------------------------------------------------
    @staticmethod
    def key(terrain_version: str, start: Cell, goal: Cell, profile: str | VehicleProfile,
            options: PlanOptions) -> CacheKey:
        """The cache key of a request (see the module Notes for what counts)."""
        opts: OptionsKey = (options.algorithm, options.effective_alpha,
                            options.effective_heuristic, int(options.connectivity),
                            options.balance)
        return CacheKey(str(terrain_version), (int(start[0]), int(start[1])),
                        (int(goal[0]), int(goal[1])), profile, opts)

    # -- lookups ------------------------------------------------------------------------
    def get(self, key: CacheKey) -> PlanResult | None:
        """The cached result of ``key`` (now the most recently used), or None; counted."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                self._misses += 1
                return None
            self._entries.move_to_end(key)
            self._hits += 1
            return entry.result

    def lookup(self, key: CacheKey) -> tuple[PlanResult, bytes | None] | None:
        """Like :meth:`get`, with the ``body`` stored beside the result (None if none was)."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                self._misses += 1
                return None
            self._entries.move_to_end(key)
            self._hits += 1
            return entry.result, entry.body

    def put(self, key: CacheKey, result: PlanResult, body: bytes | None = None, *,
            index: bool = True) -> None:
        """Store ``result`` under ``key`` (replacing any), evicting the least recently used.

        ``body`` is kept beside it for :meth:`lookup`: the service stores the
        result's encoded Route part (:func:`dispatcher.protocol.route_body.planned_part`),
        so a hit is answered without encoding the waypoints again.

        ``index=False`` stores the entry at once without its spatial index (about
        0.15 ms for a route of 300 cells): a caller that answers first builds it
        afterwards with :meth:`index`. Until then any invalidation of its version
        drops it (dropping is always safe).
        """
        if self.max_entries == 0:
            return
        entry = _Entry(result, body, None, None, frozenset())
        if index:
            entry = self._indexed(entry)
        with self._lock:
            if key in self._entries:
                self._remove(key)
            self._entries[key] = entry
            self._add_index(key, entry)
            self._by_version.setdefault(key.terrain_version, set()).add(key)
            self._bytes += _size(entry)
            while len(self._entries) > self.max_entries or (
                    self.max_bytes is not None and self._bytes > self.max_bytes):
                self._remove(next(iter(self._entries)))
                self._evictions += 1

    def index(self, key: CacheKey) -> None:
        """Build the spatial index of an entry stored with ``index=False`` (if still there)."""
        with self._lock:
            entry = self._entries.get(key)
        if entry is None or entry.cols is not None:
            return
        built = self._indexed(entry)
        with self._lock:
            if self._entries.get(key) is entry:  # not replaced or dropped meanwhile
                self._entries[key] = built
                self._add_index(key, built)

    def _indexed(self, entry: _Entry) -> _Entry:
        cells = entry.result.path
        cols, rows = cells[:, 0].copy(), cells[:, 1].copy()
        tiles = frozenset(zip((cols // self.tile).tolist(), (rows // self.tile).tolist(),
                              strict=True))
        return _Entry(entry.result, entry.body, cols, rows, tiles)

    def _add_index(self, key: CacheKey, entry: _Entry) -> None:
        if entry.cols is None:
            self._unindexed.add(key)
            return
        self._unindexed.discard(key)
        for t in entry.tiles:
            self._by_tile.setdefault(t, set()).add(key)

    def _drop_unindexed(self, version: str | None) -> int:
        """Drop the entries without a spatial index (of ``version``, or all); how many."""
        keys = [k for k in self._unindexed if version is None or k.terrain_version == version]
        for k in keys:
            self._remove(k)
        return len(keys)

    # -- invalidation ------------------------------------------------------------------
    def drop_crossing(self, changed: NDArray[np.bool_], *, version: str | None = None) -> int:
        """Drop the entries whose route passes through a cell where ``changed`` is true.

        Parameters
        ----------
        changed
            Boolean mask ``(rows, cols)`` of the terrain the routes were planned
            on (e.g. :attr:`dispatcher.terrain_edit.TerrainEdit.changed`). Route
            cells outside its shape count as unchanged.
        version
            Only entries of this terrain version; default all.

        Returns
        -------
        int
            Number of entries dropped.
        """
        changed = np.asarray(changed, dtype=bool)
        if changed.ndim != 2:
            raise ValueError(f"changed must be a 2-D mask (rows, cols), got shape {changed.shape}")
        rs, cs = np.nonzero(changed)
        if len(rs) == 0:
            return 0
        tiles = set(zip((cs // self.tile).tolist(), (rs // self.tile).tolist(), strict=True))
        n_rows, n_cols = changed.shape
        with self._lock:
            dropped = self._drop_unindexed(version)
            candidates: set[CacheKey] = set()
            for t in tiles:
                candidates |= self._by_tile.get(t, set())
            for key in candidates:
                if version is not None and key.terrain_version != version:
                    continue
                e = self._entries[key]
                assert e.cols is not None and e.rows is not None  # listed in _by_tile
                ok = (e.cols < n_cols) & (e.rows < n_rows) & (e.cols >= 0) & (e.rows >= 0)
                if changed[e.rows[ok], e.cols[ok]].any():
                    self._remove(key)
                    dropped += 1
        return dropped

    def carry_over(self, old_version: str, new_version: str,
                   touched: NDArray[np.bool_]) -> tuple[int, int]:
        """Move the entries of ``old_version`` that touch no ``touched`` cell to ``new_version``.

        For an update that only blocks cells: a route that avoids every
        changed cell (and its neighbours, for the corners of diagonal moves)
        is still legal and costs the same, and no other route got cheaper, so
        an optimal route stays optimal. The other entries of ``old_version``
        are dropped. Returns ``(kept, dropped)``.
        """
        dropped = self.drop_crossing(touched, version=old_version)
        with self._lock:
            keys = list(self._by_version.get(old_version, ()))
            moved = [(k, self._entries[k]) for k in keys]
            for k in keys:
                self._remove(k)
        for k, entry in moved:
            new_key = k._replace(terrain_version=new_version)
            with self._lock:
                self._entries[new_key] = entry
                self._bytes += _size(entry)
                self._add_index(new_key, entry)
                self._by_version.setdefault(new_version, set()).add(new_key)
        return len(moved), dropped

    def drop_version(self, version: str) -> int:
        """Drop every entry of terrain ``version``; returns how many."""
        with self._lock:
            keys = list(self._by_version.get(version, ()))
            for key in keys:
                self._remove(key)
            return len(keys)

    def clear(self) -> None:
        """Drop everything (the counters stay)."""
        with self._lock:
            self._entries.clear()
            self._by_tile.clear()
            self._by_version.clear()
            self._unindexed.clear()
            self._bytes = 0

    def _remove(self, key: CacheKey) -> None:
        entry = self._entries.pop(key)
        self._bytes -= _size(entry)
        self._unindexed.discard(key)
        for t in entry.tiles:
            keys = self._by_tile[t]
            keys.discard(key)
            if not keys:
                del self._by_tile[t]
        keys = self._by_version[key.terrain_version]
        keys.discard(key)
        if not keys:
            del self._by_version[key.terrain_version]

    # -- counters -----------------------------------------------------------------------
    @property
    def hits(self) -> int:
        with self._lock:
            return self._hits

    @property
    def misses(self) -> int:
        with self._lock:
            return self._misses

    @property
    def evictions(self) -> int:
        """Entries dropped to make room (not by invalidation)."""
        with self._lock:
            return self._evictions

    @property
    def nbytes(self) -> int:
        """The estimated bytes held (see ``max_bytes``)."""
        with self._lock:
            return self._bytes

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._entries

    def __repr__(self) -> str:
        with self._lock:
            return (f"RouteCache({len(self._entries)}/{self.max_entries} entries, "
                    f"hits={self._hits}, misses={self._misses})")
