"""Planner pools: outcomes equal direct ``plan()``, errors map to wire codes, versions, crashes.

Both pools run the same contract tests. Waits are bounded by ``TIMEOUT``;
ordering that the tests depend on is forced with events (a done callback that
holds the results thread, a SIGSTOPped worker), never with sleeps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome, ProcessPool, ThreadPool
from dispatcher.protocol import ErrorCode
from dispatcher.protocol.route_body import planned_part
from planner import PlanOptions, Terrain, VehicleProfile, plan
from planner.search import ALGORITHMS
from planner.synthetic import builtin_terrain

TIMEOUT = 30.0
PROFILE = VehicleProfile()
PAIRS = [("shovel-1", "crusher"), ("park", "shovel-2"), ("dump-1", "shovel-3")]


class Collector:
    """A done callback that records outcomes; ``wait(n)`` until ``n`` have arrived."""

    def __init__(self) -> None:
        self.outcomes: list[PlanOutcome] = []
        self._cv = threading.Condition()

    def __call__(self, outcome: PlanOutcome) -> None:
        with self._cv:
            self.outcomes.append(outcome)
            self._cv.notify_all()

    def wait(self, n: int) -> list[PlanOutcome]:
        with self._cv:
            assert self._cv.wait_for(lambda: len(self.outcomes) >= n, TIMEOUT), (
                f"{len(self.outcomes)} of {n} outcomes after {TIMEOUT} s")
            return list(self.outcomes)

    def by_id(self) -> dict[int, PlanOutcome]:
        ids = [o.job_id for o in self.outcomes]
        assert len(ids) == len(set(ids)), f"a job was answered twice: {sorted(ids)}"
        return {o.job_id: o for o in self.outcomes}


class Gate:
    """A done callback that holds the pool's callback thread until ``release()``."""

    def __init__(self) -> None:
        self.entered = threading.Event()
        self._open = threading.Event()

    def __call__(self, outcome: PlanOutcome) -> None:
        self.entered.set()
        assert self._open.wait(TIMEOUT)

    def release(self) -> None:
        self._open.set()


def job(terrain: Terrain, job_id: int, start, goal, **options) -> PlanJob:
    cell = terrain.locations.get
    return PlanJob(job_id, terrain.version, cell(start, start), cell(goal, goal), PROFILE,
                   PlanOptions(**options))


def same_route(got, want) -> bool:
    """The same route as ``plan()``'s, which leaves ``drive_eta_s`` (set by answer()) unset."""
    return (dataclasses.replace(got, plan_ms=0.0, drive_eta_s=None)
            == dataclasses.replace(want, plan_ms=0.0, drive_eta_s=None)
            and got.drive_eta_s is not None and got.drive_eta_s > got.eta_s)


@pytest.fixture(scope="module")
def demo() -> Terrain:
    # a copy of its own: another test's dispatcher may have built distance fields on the shared
    # built-in object, and a pool answers with the optimum where a field covers the route
    return builtin_terrain("demo").replace()


@pytest.fixture(scope="module")
def walled() -> Terrain:
    """Flat 20 x 20 cells of 4 m, cut in two by a wall at column 10."""
    blocked = np.zeros((20, 20), dtype=bool)
    blocked[:, 10] = True
    return Terrain(np.zeros((20, 20)), blocked, cell_x=4.0, cell_y=4.0,
                   locations={"west": (2, 5), "east": (15, 5), "wall": (10, 5)})


PoolFactory = Callable[..., PlannerPool]


@pytest.fixture(params=["thread", "process"])
def make_pool(request) -> Iterator[PoolFactory]:
    pools: list[PlannerPool] = []

    def make(terrain: Terrain, **kwargs) -> PlannerPool:
        cls = ThreadPool if request.param == "thread" else ProcessPool
        pool = cls(terrain, **kwargs)
        pools.append(pool)
        return pool

    yield make
    for pool in pools:
        pool.close()


@pytest.fixture
def process_pool(demo: Terrain) -> Iterator[ProcessPool]:
    pool = ProcessPool(demo, workers=2)
    yield pool
    pool.close()


# --------------------------------------------------------------------------- both pools
def test_results_equal_direct_plan(make_pool: PoolFactory, demo: Terrain):
    pool = make_pool(demo, workers=2)
    jobs = [job(demo, i, s, g, algorithm=a)
            for i, (a, (s, g)) in enumerate((a, p) for a in ALGORITHMS for p in PAIRS)]
    got = Collector()
    for j in jobs:
        pool.submit(j, got)
    got.wait(len(jobs))
    outcomes = got.by_id()
    for j in jobs:
        o = outcomes[j.job_id]
        assert o.error is None and o.result is not None, o.error
        assert same_route(o.result, plan(demo, j.start, j.goal, j.profile, j.options))
        assert o.result.terrain_version == demo.version
        assert o.queued_ms >= 0 and o.worker_ms > 0 and o.worker
    assert pool.in_flight() == 0


def test_every_route_comes_encoded_with_its_result(make_pool: PoolFactory,
                                                   demo: Terrain, walled: Terrain):
    pool = make_pool(demo, workers=2)
    got = Collector()
    jobs = [job(demo, i, *PAIRS[i % 3], algorithm=ALGORITHMS[i % 4]) for i in range(8)]
    for j in jobs:
        pool.submit(j, got)
    for outcome in got.wait(len(jobs)):
        assert outcome.result is not None and outcome.planned_json is not None
        # an independent encode of the same route: pydantic's Route, its planned part
        route = json.loads(b"{" + outcome.planned_json + b"}")
        assert route["waypoints"] == [list(w) for w in outcome.result.waypoints]
        assert route["eta_s"] == outcome.result.planned_eta_s
        assert route["cruise_eta_s"] == outcome.result.eta_s
        assert outcome.planned_json == planned_part(outcome.result)
    # no route, no encoding
    other = make_pool(walled, workers=1)
    failed = Collector()
    other.submit(job(walled, 99, "west", "east"), failed)
    (o,) = failed.wait(1)
    assert o.error is not None and o.result is None and o.planned_json is None


def test_errors_map_to_protocol_codes(make_pool: PoolFactory, walled: Terrain):
    pool = make_pool(walled, workers=1)
    cases = {
        ErrorCode.UNREACHABLE: job(walled, 0, "west", "east"),
        ErrorCode.START_BLOCKED: job(walled, 1, "wall", "east"),
        ErrorCode.GOAL_BLOCKED: job(walled, 2, "west", "wall"),
        ErrorCode.OUT_OF_BOUNDS: job(walled, 3, (2, 5), (25, 5)),
        ErrorCode.TIMEOUT: job(walled, 4, (0, 0), (9, 19), algorithm="exact", max_expansions=1),
    }
    got = Collector()
    for j in cases.values():
        pool.submit(j, got)
    got.wait(len(cases))
    outcomes = got.by_id()
    for code, j in cases.items():
        o = outcomes[j.job_id]
        assert o.result is None and o.error is not None
        assert o.error.code == code, (code, o.error)
    assert outcomes[0].error.field == "goal"
    assert pool.in_flight() == 0


def test_in_flight_counts_down_and_close_refuses_new_jobs(make_pool: PoolFactory,
                                                          demo: Terrain):
    pool = make_pool(demo, workers=1)
    gate, got = Gate(), Collector()
    pool.submit(job(demo, 0, "shovel-1", "crusher"), gate)
    assert gate.entered.wait(TIMEOUT)  # the callback thread is held: nothing else is answered
    for i in range(1, 4):
        pool.submit(job(demo, i, "park", "shovel-2"), got)
    assert pool.in_flight() == 3
    gate.release()
    got.wait(3)
    assert pool.in_flight() == 0
    closer = threading.Thread(target=pool.close)
    closer.start()
    closer.join(TIMEOUT)
    assert not closer.is_alive()
    pool.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        pool.submit(job(demo, 9, "park", "crusher"), got)


def test_close_answers_accepted_jobs_first(make_pool: PoolFactory, demo: Terrain):
    pool = make_pool(demo, workers=2)
    got = Collector()
    for i in range(12):
        pool.submit(job(demo, i, *PAIRS[i % 3], algorithm=ALGORITHMS[i % 4]), got)
    pool.close()
    assert len(got.by_id()) == 12 and all(o.ok for o in got.outcomes)
    assert pool.in_flight() == 0


def test_close_from_a_done_callback_is_refused(make_pool: PoolFactory, demo: Terrain):
    pool = make_pool(demo, workers=1)
    errors: list[BaseException] = []
    done = threading.Event()

    def close_here(outcome: PlanOutcome) -> None:
        try:
            pool.close()
        except RuntimeError as exc:
            errors.append(exc)
        done.set()

    pool.submit(job(demo, 0, "park", "crusher"), close_here)
    assert done.wait(TIMEOUT)
    assert len(errors) == 1 and "callback" in str(errors[0])


def test_a_job_on_an_old_version_gets_conflict(make_pool: PoolFactory, demo: Terrain):
    pool = make_pool(demo, workers=1)
    stale = dataclasses.replace(job(demo, 0, "park", "crusher"), terrain_version="0" * 16)
    got = Collector()
    pool.submit(stale, got)
    (o,) = got.wait(1)
    assert o.error is not None and o.error.code == ErrorCode.CONFLICT
    assert "no longer current" in o.error.message
    assert pool.in_flight() == 0


def test_set_terrain_switches_later_jobs(make_pool: PoolFactory, demo: Terrain):
    pool = make_pool(demo, workers=2)
    start, goal = demo.locations["shovel-1"], demo.locations["crusher"]
    first = plan(demo, start, goal)
    blocked = demo.blocked.copy()
    c, r = first.cells[len(first.cells) // 2]
    blocked[r - 1:r + 2, c - 1:c + 2] = True  # cut the first route
    new = demo.replace(blocked=blocked)
    got = Collector()
    pool.submit(job(demo, 0, start, goal), got)
    pool.set_terrain(new)
    pool.submit(job(new, 1, start, goal), got)
    pool.submit(job(demo, 2, start, goal), got)  # resolved against the old version
    got.wait(3)
    outcomes = got.by_id()
    assert outcomes[0].result is not None and outcomes[0].result.terrain_version == demo.version
    assert outcomes[1].result is not None and outcomes[1].result.terrain_version == new.version
    assert same_route(outcomes[1].result, plan(new, start, goal))
    assert (c, r) not in outcomes[1].result.cells
    assert outcomes[2].error is not None and outcomes[2].error.code == ErrorCode.CONFLICT


# --------------------------------------------------------------------------- processes
def _path_of_current(pool: ProcessPool) -> str:
    (version,) = [v for k, v in pool._versions.items() if k == pool.terrain_version]
    return version.shared.spec.path


def test_old_block_is_unlinked_once_unused(process_pool: ProcessPool, demo: Terrain):
    pool = process_pool
    old_path = _path_of_current(pool)
    one_block = pool.shm_bytes
    gate, got = Gate(), Collector()
    pool.submit(job(demo, 0, "park", "crusher"), gate)
    assert gate.entered.wait(TIMEOUT)  # results are not read until the gate opens
    pool.submit(job(demo, 1, "shovel-1", "crusher"), got)  # in flight on the old version
    new = demo.replace(blocked=demo.blocked | (demo.z > np.quantile(demo.z, 0.99)))
    pool.set_terrain(new)
    assert os.path.exists(old_path) and pool.shm_bytes == 2 * one_block
    gate.release()
    (o,) = got.wait(1)
    assert o.result is not None and o.result.terrain_version == demo.version
    assert not os.path.exists(old_path)  # unlinked before the last old job was answered
    assert pool.shm_bytes == one_block and os.path.exists(_path_of_current(pool))
    # one job per worker, sent after the release: once answered, both have unmapped the block
    gate = Gate()
    pool.submit(job(new, 2, "park", "crusher"), gate)
    assert gate.entered.wait(TIMEOUT)
    pool.submit(job(new, 3, "park", "crusher"), got)
    pool.submit(job(new, 4, "park", "shovel-1"), got)
    gate.release()
    outcomes = got.wait(3)[1:]
    assert {o.result.terrain_version for o in outcomes} == {new.version}
    assert {o.worker for o in outcomes} == {f"pid {p}" for p in pool.worker_pids()}
    old_name = os.path.basename(old_path)
    for pid in pool.worker_pids():
        with open(f"/proc/{pid}/maps") as f:
            maps = f.read()
        assert old_name not in maps
        assert os.path.basename(_path_of_current(pool)) in maps


def test_workers_are_separate_processes(process_pool: ProcessPool, demo: Terrain):
    pool = process_pool
    pids = pool.worker_pids()
    assert len(set(pids)) == 2 and os.getpid() not in pids
    gate, got = Gate(), Collector()
    pool.submit(job(demo, 0, "park", "crusher"), gate)
    assert gate.entered.wait(TIMEOUT)  # no window empties while held: jobs alternate
    for i in range(1, 5):
        pool.submit(job(demo, i, *PAIRS[i % 3]), got)
    gate.release()
    got.wait(4)
    assert {o.worker for o in got.outcomes} == {f"pid {p}" for p in pids}


def test_killed_worker_is_replaced_and_its_jobs_rerun(process_pool: ProcessPool,
                                                      demo: Terrain):
    pool = process_pool
    victim = pool.worker_pids()[0]
    os.kill(victim, signal.SIGSTOP)  # it takes jobs into its window but answers none
    got = Collector()
    n = 12
    try:
        for i in range(n):
            pool.submit(job(demo, i, *PAIRS[i % 3], algorithm=ALGORITHMS[i % 4]), got)
    finally:
        os.kill(victim, signal.SIGKILL)
    got.wait(n)
    outcomes = got.by_id()
    assert len(outcomes) == n
    for i, o in outcomes.items():
        assert o.error is None and o.result is not None, (i, o.error)
        assert o.worker != f"pid {victim}"
    assert pool.restarts == 1
    pids = pool.worker_pids()
    assert victim not in pids and len(set(pids)) == 2
    pool.submit(job(demo, n, "park", "crusher"), got)  # still working
    assert got.wait(n + 1)[-1].ok
    assert pool.in_flight() == 0


def test_close_without_a_timeout_is_bounded_and_kills_a_hung_worker(
        demo: Terrain, monkeypatch: pytest.MonkeyPatch):
    import dispatcher.pool.processes as workers

    monkeypatch.setattr(workers, "CLOSE_TIMEOUT_S", 0.5)  # the default bound, shortened
    pool = ProcessPool(demo, workers=1)
    (pid,) = pool.worker_pids()
    got = Collector()
    os.kill(pid, signal.SIGSTOP)  # hung: it holds the job and reads nothing more
    try:
        pool.submit(job(demo, 0, "park", "crusher"), got)
        pool.close()  # no timeout_s given
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    (o,) = got.wait(1)
    assert o.error is not None and o.error.code == ErrorCode.UNAVAILABLE  # retryable
    assert "closed before this job finished" in o.error.message
    with pytest.raises(ProcessLookupError):  # killed and reaped by close()
        os.kill(pid, 0)
    assert pool.in_flight() == 0 and pool.shm_bytes == 0


class _ExitOnUnpickle:
    """A job field whose unpickling kills the worker that receives it."""

    def __reduce__(self):
        return (os._exit, (7,))


def test_a_job_that_crashes_workers_twice_gets_internal(process_pool: ProcessPool,
                                                        demo: Terrain):
    pool = process_pool
    got = Collector()
    poison = dataclasses.replace(job(demo, 0, "park", "crusher"), profile=_ExitOnUnpickle())
    pool.submit(poison, got)
    (o,) = got.wait(1)
    assert o.error is not None and o.error.code == ErrorCode.INTERNAL
    assert o.error.message == "planning worker crashed"
    assert pool.restarts == 2
    pool.submit(job(demo, 1, "park", "crusher"), got)
    assert got.wait(2)[-1].ok
    assert pool.in_flight() == 0


_ORPHAN_PARENT = """
import sys
from dispatcher.pool import ProcessPool
from planner.synthetic import builtin_terrain
pool = ProcessPool(builtin_terrain("demo"), workers=2)
print(*pool.worker_pids(), flush=True)
sys.stdin.read()
"""


def test_workers_exit_when_the_parent_is_killed():
    parent = subprocess.Popen([sys.executable, "-c", _ORPHAN_PARENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([parent.stdout], [], [], TIMEOUT)
        assert ready, "the pool did not start"
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2
        fds = [os.pidfd_open(p) for p in pids]
    finally:
        parent.kill()
        parent.wait(TIMEOUT)
    try:
        deadline = time.monotonic() + TIMEOUT
        waiting = set(fds)
        while waiting and time.monotonic() < deadline:
            ready, _, _ = select.select(list(waiting), [], [], deadline - time.monotonic())
            waiting -= set(ready)
        assert not waiting, "a worker outlived its parent"
    finally:
        for fd in fds:
            os.close(fd)


def test_spawn_start_method_works_too(demo: Terrain):
    with ProcessPool(demo, workers=1, start_method="spawn") as pool:
        got = Collector()
        j = job(demo, 0, "shovel-1", "crusher", algorithm="exact")
        pool.submit(j, got)
        (o,) = got.wait(1)
        assert o.result is not None and same_route(o.result, plan(demo, j.start, j.goal,
                                                                   j.profile, j.options))


def test_a_job_past_its_deadline_is_not_planned(make_pool: PoolFactory, demo: Terrain) -> None:
    pool = make_pool(demo, workers=1)
    got = Collector()
    late = dataclasses.replace(job(demo, 1, *PAIRS[0]), deadline=time.monotonic() - 1.0)
    on_time = dataclasses.replace(job(demo, 2, *PAIRS[0]), deadline=time.monotonic() + 600.0)
    pool.submit(late, got)
    pool.submit(on_time, got)
    by_id = {o.job_id: o for o in got.wait(2)}
    assert by_id[1].result is None and by_id[1].error is not None
    assert by_id[1].error.code == ErrorCode.TIMEOUT and "not planned" in by_id[1].error.message
    assert by_id[2].result is not None and by_id[2].error is None
    assert same_route(by_id[2].result, plan(demo, *PAIRS[0], PROFILE, PlanOptions()))
