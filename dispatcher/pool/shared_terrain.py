"""One terrain version in shared memory, mapped read-only by the planning workers.

The parent (the planner pool) makes one :class:`SharedTerrain` per terrain
version: the elevation, the blocked mask, the speed caps if the terrain has
any (with the move graphs' padded inverse caps, one copy for all graphs) and
the arrays of the
:class:`~planner.graph.MoveGraph` of every ``(grade limit, connectivity)`` in
use, copied at 64-byte aligned offsets into ONE POSIX shared-memory block
``/dev/shm/pitdispatch_<pid>_<version>_<n>``. Workers receive the small
picklable :class:`TerrainSpec` and :func:`attach` it: a ``PROT_READ`` mmap of
the block and ``np.frombuffer`` views, wrapped in a
:class:`~planner.terrain.Terrain` (``known_version``: no re-hash) with the
move graphs adopted, so ``planner.plan`` runs on the shared bytes unchanged
and the terrain is in memory once per host whatever the number of workers.

Lifetime::

    parent                               worker
    SharedTerrain.create(terrain, graphs)
      copy in, close its own mapping
    .spec ------------------------------> attach(spec)  -> AttachedTerrain
                                          ... plan(attached.terrain, ...) ...
                                          attached.close()   (views, then munmap)
    .release()   (unlink; pages are freed at the last munmap)

Distance fields (:mod:`planner.fields`) are built later than their version's
block, each into a block of its own (:class:`SharedField`,
``/dev/shm/pitdispatch_<pid>_<version>_f<n>``): the parent sends its small
:class:`FieldSpec` to the workers, which :func:`attach_field` it and keep the
field with their mapping of that version; the parent releases the field
blocks with the version's.

Notes
-----
Linux only (``/dev/shm``). Views are built with ``np.frombuffer``, which holds
a buffer export: closing the mmap while a view is alive raises
``BufferError`` instead of leaving a dangling pointer (``np.ndarray(buffer=)``
keeps no export, and the next access after close is a SIGSEGV;
``../shared/WORKERS.md``). Workers never create a ``SharedMemory`` for an
existing block, so the resource tracker sees only the parent's block: if the
parent dies without :meth:`SharedTerrain.release`, the tracker unlinks it, and
if the tracker dies too, :func:`sweep_stale` at the next start removes it.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import mmap
import os
import re
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from types import TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from planner.fields import DistanceField
from planner.graph import MoveGraph, adopt_move_graph, padded_inv_cap
from planner.roads import RoadLayer
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "PREFIX",
    "ArraySpec",
    "AttachedTerrain",
    "FieldSpec",
    "GraphSpec",
    "SharedField",
    "SharedTerrain",
    "TerrainSpec",
    "attach",
    "attach_field",
    "sweep_stale",
]

log = logging.getLogger(__name__)

PREFIX = "pitdispatch"
"""Every block is named ``{PREFIX}_<creator pid>_<terrain version>_<n>``."""
SHM_DIR = "/dev/shm"
ALIGN = 64
GRAPH_ARRAYS: tuple[str, ...] = ("z", "moves", "component", "near_obstacle", "offsets", "step_xy")
"""The array fields of :class:`~planner.graph.MoveGraph`, in block order (``inv_cap``, the
same for every graph of a terrain, is kept once among the terrain's arrays)."""
TERRAIN_ARRAYS: tuple[str, ...] = ("z", "blocked", "speed_cap", "inv_cap")
"""The terrain's arrays in block order; the last two only for a terrain with speed caps."""

_serial = itertools.count()
_NAME = re.compile(rf"^{PREFIX}_(\d+)_")


@dataclass(frozen=True)
class ArraySpec:
    """Where one array lives in the block."""

    key: str
    dtype: str
    shape: tuple[int, ...]
    offset: int

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class GraphSpec:
    """One MoveGraph in the block: its scalar fields and its arrays (:data:`GRAPH_ARRAYS`)."""

    rows: int
    cols: int
    cell_x: float
    cell_y: float
    grade_limit: float
    connectivity: int
    arrays: tuple[ArraySpec, ...]


@dataclass(frozen=True)
class TerrainSpec:
    """Everything a worker needs to map one terrain version (small, picklable).

    ``arrays`` hold ``z`` and ``blocked``, and for a terrain with speed caps
    ``speed_cap`` and ``inv_cap`` (the padded inverse caps every graph adopts,
    if there is a graph); each of ``graphs`` its own arrays.
    ``locations`` are ``(name, (col, row))`` pairs; ``roads`` the terrain's road
    layer (pickled: a few kB). The terrain's ``off_limits`` mask is not carried:
    its cells are blocked anyway, and workers never edit a terrain.
    """

    shm_name: str
    version: str
    size: int
    shape: tuple[int, int]
    cell_x: float
    cell_y: float
    origin: tuple[float, float]
    locations: tuple[tuple[str, Cell], ...]
    name: str
    arrays: tuple[ArraySpec, ...]
    graphs: tuple[GraphSpec, ...]
    roads: RoadLayer | None = None

    @property
    def path(self) -> str:
        return os.path.join(SHM_DIR, self.shm_name)


def _view(buf: Any, s: ArraySpec) -> NDArray[Any]:
    # frombuffer holds a buffer export for as long as the view lives (see the module Notes)
    count = int(np.prod(s.shape, dtype=np.int64))
    return np.frombuffer(buf, dtype=np.dtype(s.dtype), count=count, offset=s.offset).reshape(
        s.shape)


def _fill(buf: memoryview | None, specs: list[ArraySpec], arrays: list[NDArray[Any]]) -> None:
    assert buf is not None
    for s, a in zip(specs, arrays, strict=True):
        _view(buf, s)[...] = a  # the temporary view (and its export) ends here


class _Block:
    """The parent's handle on one block it created: :meth:`release` unlinks it."""

    def __init__(self, shm: shared_memory.SharedMemory, shm_name: str, what: str) -> None:
        self._shm = shm
        self._name = shm_name
        self._what = what
        self._released = False

    @property
    def released(self) -> bool:
        return self._released

    def release(self) -> None:
        """Unlink the block (idempotent). Workers' mappings stay valid until they close."""
        if self._released:
            return
        self._released = True
        try:
            self._shm.unlink()
        except FileNotFoundError:  # swept by someone else: keep the tracker from retrying
            resource_tracker.unregister("/" + self._name, "shared_memory")
        log.info("%s: shared memory %s unlinked", self._what, self._name)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def _new_block(version: str, tag: str, size: int) -> shared_memory.SharedMemory:
    name = f"{PREFIX}_{os.getpid()}_{version}_{tag}{next(_serial)}"
    return shared_memory.SharedMemory(name=name, create=True, size=max(size, 1))


class SharedTerrain(_Block):
    """The parent's handle on one terrain version in shared memory.

    Build it with :meth:`create`; give :attr:`spec` to workers; call
    :meth:`release` (or leave the ``with`` block) once no worker needs the
    name any more. The parent keeps no mapping of the block.
    """

    def __init__(self, shm: shared_memory.SharedMemory, spec: TerrainSpec) -> None:
        super().__init__(shm, spec.shm_name, f"terrain {spec.version}")
        self._spec = spec

    @classmethod
    def create(cls, terrain: Terrain, graphs: list[tuple[float, int]]) -> SharedTerrain:
        """Copy ``terrain`` and its move graphs for ``graphs`` (grade limit, connectivity).

        The move graphs are built here with :meth:`MoveGraph.build` and not
        kept on ``terrain``: the parent does not plan, so it holds no private
        copy of them (about 14 B per cell per graph) once they are copied in.
        """
        keys = list(dict.fromkeys((float(g), int(c)) for g, c in graphs))
        built = [MoveGraph.build(terrain, g, c) for g, c in keys]
        arrays: list[tuple[str, NDArray[Any]]] = [("z", terrain.z), ("blocked", terrain.blocked)]
        inv_cap = padded_inv_cap(terrain) if built else None
        if terrain.speed_cap is not None:
            arrays.append(("speed_cap", terrain.speed_cap))
        if inv_cap is not None:
            arrays.append(("inv_cap", inv_cap))
        for i, graph in enumerate(built):
            arrays += [(f"graph{i}.{k}", getattr(graph, k)) for k in GRAPH_ARRAYS]
        specs: list[ArraySpec] = []
        size = 0
        for key, a in arrays:
            size = -(-size // ALIGN) * ALIGN
            specs.append(ArraySpec(key, a.dtype.str, tuple(int(n) for n in a.shape), size))
            size += a.nbytes
        by_key = {s.key: s for s in specs}
        graph_specs = tuple(
            GraphSpec(rows=g.rows, cols=g.cols, cell_x=g.cell_x, cell_y=g.cell_y,
                      grade_limit=g.grade_limit, connectivity=g.connectivity,
                      arrays=tuple(by_key[f"graph{i}.{k}"] for k in GRAPH_ARRAYS))
            for i, g in enumerate(built))
        shm = _new_block(terrain.version, "", size)
        name = shm.name
        try:
            _fill(shm.buf, specs, [a for _, a in arrays])
        except BaseException:
            shm.close()
            shm.unlink()
            raise
        shm.close()
        spec = TerrainSpec(
            shm_name=shm.name, version=terrain.version, size=max(size, 1), shape=terrain.shape,
            cell_x=terrain.cell_x, cell_y=terrain.cell_y, origin=terrain.origin,
            locations=tuple(sorted(terrain.locations.items())), name=terrain.name,
            arrays=tuple(by_key[k] for k in TERRAIN_ARRAYS if k in by_key), graphs=graph_specs,
            roads=terrain.roads)
        log.info("terrain %s in shared memory %s: %.1f MB, %d move graphs",
                 terrain.version, name, size / 1e6, len(built))
        return cls(shm, spec)

    @property
    def spec(self) -> TerrainSpec:
        return self._spec

    def __repr__(self) -> str:
        state = "released" if self._released else "live"
        return f"SharedTerrain({self._spec.shm_name!r}, {self._spec.size} B, {state})"


@dataclass(frozen=True)
class FieldSpec:
    """One distance field in a block of its own (small, picklable): where its costs are and
    what :class:`~planner.fields.DistanceField` they make."""

    shm_name: str
    version: str
    size: int
    cost: ArraySpec
    source: Cell
    name: str | None
    profile: VehicleProfile
    connectivity: int
    build_ms: float
    expanded: int
    capped: bool = False

    @property
    def path(self) -> str:
        return os.path.join(SHM_DIR, self.shm_name)


class SharedField(_Block):
    """The parent's handle on one distance field in shared memory (:meth:`create`)."""

    def __init__(self, shm: shared_memory.SharedMemory, spec: FieldSpec) -> None:
        super().__init__(shm, spec.shm_name, f"field {spec.name or spec.source} of terrain "
                                             f"{spec.version}")
        self.spec = spec

    @classmethod
    def create(cls, f: DistanceField) -> SharedField:
        """Copy ``f``'s costs into a new block."""
        a = f.cost
        shm = _new_block(f.terrain_version, "f", a.nbytes)
        cost = ArraySpec("cost", a.dtype.str, tuple(int(n) for n in a.shape), 0)
        try:
            _fill(shm.buf, [cost], [a])
        except BaseException:
            shm.close()
            shm.unlink()
            raise
        shm.close()
        return cls(shm, FieldSpec(shm.name, f.terrain_version, max(a.nbytes, 1), cost,
                                  f.source, f.name, f.profile, f.connectivity, f.build_ms,
                                  f.expanded, f.capped))


def attach_field(spec: FieldSpec) -> tuple[mmap.mmap, DistanceField]:
    """Map a field read-only: the mapping (close it once the field is dropped) and the
    field over it (no copy).

    Raises
    ------
    FileNotFoundError
        The block was already unlinked.
    """
    fd = os.open(spec.path, os.O_RDONLY)
    try:
        mm = mmap.mmap(fd, spec.size, prot=mmap.PROT_READ)
    finally:
        os.close(fd)
    f = DistanceField(spec.source, spec.profile, spec.connectivity, spec.version,
                      _view(mm, spec.cost), spec.build_ms, spec.expanded, spec.name,
                      capped=spec.capped)
    return mm, f


class AttachedTerrain:
    """A worker's read-only mapping of one :class:`TerrainSpec`; see :func:`attach`."""

    def __init__(self, spec: TerrainSpec, mm: mmap.mmap, views: dict[str, NDArray[Any]],
                 terrain: Terrain) -> None:
        self.spec = spec
        self._mm: mmap.mmap | None = mm
        self._views = views
        self._terrain: Terrain | None = terrain

    @property
    def terrain(self) -> Terrain:
        """The terrain over the shared arrays, with its move graphs adopted."""
        if self._terrain is None:
            raise RuntimeError(f"terrain {self.spec.version} was closed in this process")
        return self._terrain

    @property
    def closed(self) -> bool:
        return self._mm is None

    def close(self) -> None:
        """Drop the views, then unmap (idempotent).

        If something else still holds one of the arrays (the terrain, a
        graph), the mmap refuses to close (``BufferError``); the mapping then
        goes away with the last view instead. Never a dangling view.
        """
        mm, self._mm = self._mm, None
        if mm is None:
            return
        self._terrain = None
        self._views.clear()
        try:
            mm.close()
        except BufferError:
            log.warning("terrain %s: arrays still referenced; unmapped when the last goes",
                        self.spec.version)

    def __enter__(self) -> AttachedTerrain:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def attach(spec: TerrainSpec) -> AttachedTerrain:
    """Map ``spec`` read-only in this process (a worker); no copy of any array.

    Raises
    ------
    FileNotFoundError
        The block was already unlinked.
    """
    fd = os.open(spec.path, os.O_RDONLY)
    try:
        mm = mmap.mmap(fd, spec.size, prot=mmap.PROT_READ)
    finally:
        os.close(fd)
    try:
        views, terrain = _wrap(mm, spec)
    except BaseException:
        with contextlib.suppress(BufferError):  # else unmapped when the traceback goes
            mm.close()
        raise
    return AttachedTerrain(spec, mm, views, terrain)


def _wrap(mm: mmap.mmap, spec: TerrainSpec) -> tuple[dict[str, NDArray[Any]], Terrain]:
    views = {s.key: _view(mm, s)
             for s in (*spec.arrays, *(a for g in spec.graphs for a in g.arrays))}
    terrain = Terrain(views["z"], views["blocked"], cell_x=spec.cell_x, cell_y=spec.cell_y,
                      origin=spec.origin, locations=dict(spec.locations), name=spec.name,
                      speed_cap=views.get("speed_cap"), roads=spec.roads,
                      known_version=spec.version)
    if not (np.shares_memory(terrain.z, views["z"])
            and np.shares_memory(terrain.blocked, views["blocked"])
            and (terrain.speed_cap is None
                 or np.shares_memory(terrain.speed_cap, views["speed_cap"]))):
        raise RuntimeError("Terrain copied the shared arrays; the planner's copy rule changed")
    for i, g in enumerate(spec.graphs):
        adopt_move_graph(terrain, MoveGraph(
            terrain_version=spec.version, rows=g.rows, cols=g.cols, cell_x=g.cell_x,
            cell_y=g.cell_y, grade_limit=g.grade_limit, connectivity=g.connectivity,
            inv_cap=views.get("inv_cap"), **{k: views[f"graph{i}.{k}"] for k in GRAPH_ARRAYS}))
    return views, terrain


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def sweep_stale(shm_dir: str = SHM_DIR) -> list[str]:
    """Unlink ``pitdispatch_<pid>_*`` blocks whose creator ``<pid>`` is dead; their names.

    For after a crash that took the resource tracker down too (whole process
    group killed). A pid reused by an unrelated process keeps its block; pids
    of another PID namespace (a container sharing /dev/shm) are not told apart.
    """
    removed: list[str] = []
    try:
        names = os.listdir(shm_dir)
    except FileNotFoundError:
        return removed
    for name in sorted(names):
        m = _NAME.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        try:
            os.unlink(os.path.join(shm_dir, name))
        except FileNotFoundError:
            continue
        removed.append(name)
        log.warning("removed stale shared-memory block %s (its process is gone)", name)
    return removed
