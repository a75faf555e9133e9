"""One terrain version in shared memory: round trip, read-only zero-copy views, lifetime.

Everything runs in this process: the parent side creates a block, the worker
side attaches it read-only, and the planner must give the same answers on the
attached terrain as on the original.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import pickle
import subprocess

import numpy as np
import pytest

from dispatcher.pool.shared_terrain import (
    GRAPH_ARRAYS,
    SHM_DIR,
    SharedTerrain,
    TerrainSpec,
    attach,
    sweep_stale,
)
from planner import PlanOptions, Terrain, plan
from planner.graph import MoveGraph, move_graph
from planner.search import ALGORITHMS
from planner.synthetic import builtin_terrain

GRAPHS = [(0.15, 8), (0.15, 4), (0.10, 8)]
PAIRS = [("shovel-1", "crusher"), ("park", "shovel-2"), ("dump-1", "shovel-3")]


@pytest.fixture(scope="module")
def demo() -> Terrain:
    return builtin_terrain("demo")


@pytest.fixture
def shared(demo: Terrain):
    with SharedTerrain.create(demo, GRAPHS) as s:
        yield s


def _base_object(a: np.ndarray) -> object:
    """The object at the end of ``a``'s base chain (the buffer owner)."""
    obj: object = a
    while isinstance(obj, np.ndarray) and obj.base is not None:
        obj = obj.base
    return obj.obj if isinstance(obj, memoryview) else obj


def test_round_trip_gives_identical_arrays_and_version(demo: Terrain, shared: SharedTerrain):
    spec = pickle.loads(pickle.dumps(shared.spec))  # as a worker receives it
    assert spec == shared.spec
    assert shared.spec.shm_name.startswith(f"pitdispatch_{os.getpid()}_{demo.version}_")
    with attach(spec) as at:
        t = at.terrain
        assert t.version == demo.version
        assert (t.shape, t.cell_x, t.cell_y, t.origin, dict(t.locations), t.name) == (
            demo.shape, demo.cell_x, demo.cell_y, demo.origin, dict(demo.locations), demo.name)
        np.testing.assert_array_equal(t.z, demo.z)
        np.testing.assert_array_equal(t.blocked, demo.blocked)
        for grade, conn in GRAPHS:
            got, want = move_graph(t, grade, conn), MoveGraph.build(demo, grade, conn)
            assert got.terrain_version == demo.version
            assert (got.rows, got.cols, got.grade_limit, got.connectivity) == (
                want.rows, want.cols, want.grade_limit, want.connectivity)
            for k in GRAPH_ARRAYS:
                np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
                assert getattr(got, k).dtype == getattr(want, k).dtype
        del t, got


def test_offsets_are_aligned_and_inside_the_block(shared: SharedTerrain):
    spec = shared.spec
    every = [*spec.arrays, *(a for g in spec.graphs for a in g.arrays)]
    assert len(every) == 2 + len(GRAPHS) * len(GRAPH_ARRAYS)
    assert all(a.offset % 64 == 0 for a in every)
    assert max(a.offset + a.nbytes for a in every) <= spec.size
    assert os.path.getsize(spec.path) >= spec.size


def test_attached_arrays_are_read_only_views_of_the_mapping(shared: SharedTerrain):
    with attach(shared.spec) as at:
        t = at.terrain
        graph = move_graph(t, 0.15, 8)
        for a in (t.z, t.blocked, graph.z, graph.moves, graph.component, graph.near_obstacle):
            assert not a.flags.writeable
            assert isinstance(_base_object(a), mmap.mmap)  # a view, not a copy
            with pytest.raises(ValueError):
                a.setflags(write=True)
        with pytest.raises(ValueError):
            t.z[0, 0] = 1.0
        with pytest.raises(ValueError):
            graph.moves[0] = 0
        assert _base_object(t.z) is _base_object(graph.moves)  # one mapping for all
        del t, graph, a


def test_plan_on_the_attached_terrain_equals_the_original(demo: Terrain, shared: SharedTerrain):
    with attach(shared.spec) as at:
        for algorithm in ALGORITHMS:
            for start, goal in PAIRS:
                options = PlanOptions(algorithm=algorithm)  # type: ignore[arg-type]
                want = plan(demo, start, goal, options=options)
                got = plan(at.terrain, start, goal, options=options)
                assert got.cells == want.cells
                assert got.cost == want.cost
                assert dataclasses.replace(got, plan_ms=0.0) == dataclasses.replace(
                    want, plan_ms=0.0)


def test_close_drops_the_views(shared: SharedTerrain):
    at = attach(shared.spec)
    at.close()
    at.close()  # idempotent
    assert at.closed
    with pytest.raises(RuntimeError, match="closed"):
        _ = at.terrain


def test_close_with_a_live_array_neither_fails_nor_dangles(shared: SharedTerrain):
    at = attach(shared.spec)
    z = at.terrain.z
    at.close()  # the mmap refuses to close while z lives; unmapped when z goes
    assert float(z.sum()) == float(builtin_terrain("demo").z.sum())


def test_release_unlinks_and_is_idempotent(demo: Terrain):
    s = SharedTerrain.create(demo, [(0.15, 8)])
    path = s.spec.path
    assert os.path.exists(path)
    at = attach(s.spec)
    s.release()
    assert not os.path.exists(path)
    s.release()
    assert s.released
    # an existing mapping stays valid; a new attach fails
    assert at.terrain.z[3, 4] == demo.z[3, 4]
    at.close()
    with pytest.raises(FileNotFoundError):
        attach(s.spec)


def test_context_manager_releases(demo: Terrain):
    with SharedTerrain.create(demo, []) as s:
        spec: TerrainSpec = s.spec
        assert spec.graphs == ()
        with attach(spec) as at:
            np.testing.assert_array_equal(at.terrain.z, demo.z)
    assert not os.path.exists(spec.path)


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait(timeout=10)
    return proc.pid


def test_sweep_stale_removes_blocks_of_dead_processes_only(tmp_path):
    dead = tmp_path / f"pitdispatch_{_dead_pid()}_0123456789abcdef_0"
    live = tmp_path / f"pitdispatch_{os.getpid()}_0123456789abcdef_0"
    other = tmp_path / "someone_else_1_2"
    for p in (dead, live, other):
        p.write_bytes(b"\0" * 64)
    assert sweep_stale(str(tmp_path)) == [dead.name]
    assert not dead.exists() and live.exists() and other.exists()


def test_sweep_stale_in_dev_shm():
    path = os.path.join(SHM_DIR, f"pitdispatch_{_dead_pid()}_feedfacefeedface_0")
    fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    os.close(fd)
    try:
        sweep_stale()  # another test process may sweep it first: only check it is gone
        assert not os.path.exists(path)
    finally:
        if os.path.exists(path):
            os.unlink(path)
