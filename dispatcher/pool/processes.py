"""Planner worker processes over one shared-memory terrain (``pitdispatch serve --workers N``).

For crash isolation: a worker that dies takes only its jobs with it. The
default pool is :class:`~dispatcher.pool.threads.ThreadPool`.

A :class:`ProcessPool` keeps a version's block while it is current or some
accepted job names it; then it tells the workers to unmap it and unlinks it
(the name goes at once, the pages with the last unmap). So a worker maps the
current version plus the few that unanswered jobs still use (one, in steady
state).

Crashes. When a worker dies, it is respawned and its unanswered jobs go back
to the front of the queue. The job it was running (the oldest one sent to it)
is charged with the crash; a job charged twice gets ``internal`` "planning
worker crashed". A slot whose worker dies three times in a row before it is
ready is given up; with no worker left, jobs get ``internal``.

Distance fields (``fields``): the parent maps each version's block
read-only itself, a :class:`~dispatcher.pool.fields.FieldKeeper` builds the
named places' fields on that mapping in a parent thread, and each field
goes into a shared block of its own that the parent sends to every worker
(and to a respawned one with its versions); the field blocks go with their
version's. Field building is the only planning the parent does.
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import multiprocessing as mp
import os
import pickle
import signal
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

from dispatcher.errors import to_error
from dispatcher.pool.base import (
    Done,
    PlanJob,
    PlannerPool,
    call_done,
    conflict,
    outcome_of,
    plan_job,
    warm_kernels,
)
from dispatcher.pool.fields import FieldKeeper, FieldPolicy
from dispatcher.pool.shared_terrain import (
    AttachedTerrain,
    FieldSpec,
    SharedField,
    SharedTerrain,
    TerrainSpec,
    attach,
    attach_field,
    sweep_stale,
)
from dispatcher.protocol import Error, ErrorCode
from planner.fields import DistanceField, fields_of
from planner.search import PlanResult
from planner.terrain import Terrain

__all__ = ["CLOSE_TIMEOUT_S", "WINDOW", "ProcessPool"]

log = logging.getLogger(__name__)

WINDOW = 4
"""Jobs sent ahead to one worker process; the rest wait in the parent, so a
new job goes to whichever worker frees up first."""
_MAX_STARTUP_FAILURES = 3
_STOP_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 10.0
"""How long :meth:`ProcessPool.close` waits for accepted jobs by default: well past
the service's per-search time budget (2 s), so only a hung worker reaches it."""


@dataclass(eq=False)
class _Entry:
    job: PlanJob
    done: Done
    submitted: float  # time.monotonic(): one clock for every process on the host
    crashes: int = 0
    counted: bool = False  # in its version's ``pending``


@dataclass(frozen=True, eq=False)
class _Answer:
    """An accepted job's result, waiting for the results thread to deliver it."""

    entry: _Entry
    result: PlanResult | None
    error: Error | None
    started: float
    worker_ms: float
    worker: str


@dataclass(eq=False)
class _Version:
    shared: SharedTerrain
    pending: int = 0  # accepted jobs naming this version, not yet answered
    fields: list[SharedField] = field(default_factory=list)
    mapped: AttachedTerrain | None = None
    """The parent's own mapping, that fields are built on (never closed here: dropped,
    it unmaps when the field builder lets go of its last array)."""

    def release(self) -> None:
        for f in self.fields:
            f.release()
        self.shared.release()


@dataclass(eq=False)
class _Slot:
    index: int
    proc: BaseProcess | None = None
    conn: Connection | None = None
    sent: deque[_Entry] = field(default_factory=deque)
    ready: bool = False
    startup_failures: int = 0


def _send(conn: Connection, message: tuple[Any, ...]) -> None:
    conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


class ProcessPool(PlannerPool):
    """Plan in ``workers`` persistent processes that map the terrain read-only.

    Parameters
    ----------
    terrain
        The first terrain version.
    workers
        Number of worker processes.
    grade_limits, connectivities
        The move graphs put in shared memory with each version (every
        combination). A job needing another one makes its worker build a
        private copy (slow on big grids, and memory per worker).
    start_method
        ``"forkserver"`` (default: workers fork from a server that has the
        planner imported), or ``"spawn"``. The program's ``__main__`` must be
        import-safe (an ``if __name__ == "__main__"`` guard).
    window
        Jobs sent ahead to each worker (:data:`WINDOW`).
    start_timeout_s
        How long to wait for every worker to be ready.
    fields
        Distance fields to build for each version and share with the workers
        (see the module docstring); None: none.

    Notes
    -----
    One results thread waits on every worker's pipe and process sentinel; it
    calls the ``done`` callbacks, so they must be quick. A new job goes to the
    worker with the fewest jobs in its window, or waits in the parent's queue
    when every window is full. Workers ignore SIGINT (the parent stops them)
    and exit on their own within a second if the parent dies. Linux only.
    """

    def __init__(self, terrain: Terrain, workers: int = 2,
                 grade_limits: Iterable[float] = (0.15,), start_method: str = "forkserver", *,
                 connectivities: Iterable[int] = (8,), window: int = WINDOW,
                 start_timeout_s: float = 120.0, fields: FieldPolicy | None = None) -> None:
        if workers < 1:
            raise ValueError(f"a ProcessPool needs at least one worker, got {workers}")
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self.workers = workers
        self.window = window
        self.restarts = 0
        self._graphs = [(float(g), int(c)) for g in grade_limits for c in connectivities]
        self._ctx = mp.get_context(start_method)
        if start_method == "forkserver":  # ignored once this process's forkserver runs
            self._ctx.set_forkserver_preload([__name__])
        sweep_stale()
        warm_kernels()
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._close_lock = threading.Lock()
        self._versions: dict[str, _Version] = {}
        self._current = terrain.version
        self._backlog: deque[_Entry] = deque()
        # answers to deliver on the results thread, in order (outside the lock)
        self._local: list[_Answer] = []
        self._in_flight = 0
        self._delivering = 0
        self._closing = False
        self._stopping = False
        self._closed = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._slots = [_Slot(i) for i in range(workers)]
        self._thread: threading.Thread | None = None
        self.fields = FieldKeeper(fields, keep=self._share_field) if fields else None
        try:
            self._versions[self._current] = self._new_version(terrain)
            with self._lock:
                for slot in self._slots:
                    self._spawn(slot)
            self._await_ready(start_timeout_s)
        except BaseException:
            self._teardown()
            raise
        self._thread = threading.Thread(target=self._results_loop, daemon=True,
                                        name="pitdispatch-pool-results")
        self._thread.start()
        log.info("planner pool: %d worker processes (%s), terrain %s, %.1f MB shared",
                 workers, start_method, self._current, self.shm_bytes / 1e6)
        self._follow_fields(self._versions[self._current])

    # -- public -----------------------------------------------------------
    @property
    def shm_bytes(self) -> int:
        """Bytes of shared memory held now (every live terrain version and its fields)."""
        with self._lock:
            return sum(v.shared.spec.size + sum(f.spec.size for f in v.fields)
                       for v in self._versions.values())

    @property
    def terrain_version(self) -> str:
        return self._current

    def worker_pids(self) -> list[int]:
        """Pids of the live worker processes, by slot."""
        with self._lock:
            return [s.proc.pid for s in self._slots if s.proc is not None and s.proc.pid]

    def submit(self, job: PlanJob, done: Done) -> None:
        submitted = time.monotonic()
        with self._lock:
            if self._closing:
                raise RuntimeError("the planner pool is closed")
            self._in_flight += 1
            entry = _Entry(job, done, submitted)
            if job.terrain_version != self._current:
                self._answer(entry, None, conflict(job))
                self._wake()
                return
            self._versions[self._current].pending += 1
            entry.counted = True
            self._backlog.append(entry)
            self._pump()

    def set_terrain(self, terrain: Terrain) -> None:
        with self._lock:
            if self._closing:
                raise RuntimeError("the planner pool is closed")
            known = terrain.version in self._versions
        new = None if known else self._new_version(terrain)
        with self._lock:
            if self._closing or terrain.version in self._versions:
                if new is not None:
                    new.release()
                if self._closing:
                    raise RuntimeError("the planner pool is closed")
            else:
                assert new is not None
                self._versions[terrain.version] = new
                for slot in self._live():
                    self._tell(slot, ("terrain", new.shared.spec))
            old, self._current = self._current, terrain.version
            current = self._versions[self._current]
            self._retire(old)
        self._follow_fields(current)
        log.info("planner pool: terrain %s is current (was %s)", terrain.version, old)

    def in_flight(self) -> int:
        with self._lock:
            return self._in_flight

    def close(self, timeout_s: float | None = None) -> None:
        """Refuse new jobs, answer the accepted ones, stop the workers, release the memory.

        Waits for the accepted jobs at most ``timeout_s`` (default
        :data:`CLOSE_TIMEOUT_S`); jobs still unanswered then get ``unavailable`` (retryable)
        and the workers that held them are killed at once (a hung worker would
        not read the stop message). Idempotent; safe from any thread but the
        results thread (a done callback).
        """
        if threading.current_thread() is self._thread:
            raise RuntimeError("close() from a done callback would wait for itself")
        timeout_s = CLOSE_TIMEOUT_S if timeout_s is None else timeout_s
        hung: list[BaseProcess] = []
        with self._close_lock:
            if self._closed:
                return
            with self._lock:
                self._closing = True
                deadline = time.monotonic() + timeout_s
                while self._in_flight or self._delivering:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        hung = [s.proc for s in self._slots if s.sent and s.proc is not None]
                        log.warning("planner pool: %d jobs unanswered after %.1f s; killing "
                                    "%d worker(s)", self._in_flight, timeout_s, len(hung))
                        self._abandon("the planner pool closed before this job finished "
                                      "(the dispatcher is shutting down); retry",
                                      ErrorCode.UNAVAILABLE)
                        break
                    self._idle.wait(left)
                self._stopping = True
                self._wake()
            for proc in hung:
                with contextlib.suppress(OSError):
                    proc.kill()
            if self._thread is not None:
                self._thread.join()
            if self.fields is not None:
                self.fields.close()
            self._teardown()
            self._closed = True
            log.info("planner pool closed (%d worker restarts)", self.restarts)

    # -- distance fields ------------------------------------------------------
    def _new_version(self, terrain: Terrain) -> _Version:
        v = _Version(SharedTerrain.create(terrain, self._graphs))
        if self.fields is not None:
            try:
                v.mapped = attach(v.shared.spec)
            except BaseException:
                v.release()
                raise
        return v

    def _follow_fields(self, v: _Version) -> None:
        if self.fields is not None and v.mapped is not None:
            self.fields.follow(v.mapped.terrain)

    def _share_field(self, f: DistanceField) -> DistanceField:
        """The field builder's ``keep``: move ``f`` to shared memory, tell the workers."""
        shared = SharedField.create(f)
        with self._lock:
            v = self._versions.get(f.terrain_version)
            if v is None or self._closing:  # retired meanwhile: no job will name it
                shared.release()
                return f
            v.fields.append(shared)
            for slot in self._live():
                self._tell(slot, ("field", shared.spec))
        _, mapped = attach_field(shared.spec)  # the parent's copy is the shared one too
        return mapped

    # -- parent bookkeeping (callers hold self._lock) ------------------------
    def _live(self) -> list[_Slot]:
        return [s for s in self._slots if s.proc is not None]

    def _spawn(self, slot: _Slot) -> None:
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        specs = [v.shared.spec for v in self._versions.values()]
        fields = [f.spec for v in self._versions.values() for f in v.fields]
        proc = self._ctx.Process(  # type: ignore[attr-defined]
            target=_worker_main, args=(child_conn, specs, fields), daemon=True,
            name=f"pitdispatch-planner-{slot.index}")
        proc.start()
        child_conn.close()
        slot.proc, slot.conn, slot.ready = proc, parent_conn, False

    def _await_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for slot in self._slots:
            assert slot.conn is not None and slot.proc is not None
            if not slot.conn.poll(max(0.0, deadline - time.monotonic())):
                raise RuntimeError(f"planning worker {slot.proc.pid} not ready in {timeout_s} s")
            try:
                kind, _ = pickle.loads(slot.conn.recv_bytes())
            except EOFError:
                slot.proc.join(1.0)
                raise RuntimeError(f"planning worker {slot.proc.pid} exited at start "
                                   f"(code {slot.proc.exitcode})") from None
            assert kind == "ready", kind
            slot.ready = True

    def _tell(self, slot: _Slot, message: tuple[Any, ...]) -> None:
        assert slot.conn is not None
        try:
            _send(slot.conn, message)
        except OSError:  # the worker died; its sentinel will say so
            log.debug("worker %s: send failed", slot.proc.pid if slot.proc else None)

    def _pump(self) -> None:
        """Send queued jobs to the least-loaded workers with room in their window."""
        while self._backlog:
            open_slots = [s for s in self._live() if len(s.sent) < self.window]
            if not open_slots:
                if not self._live():
                    self._abandon("no planning worker is running")
                return
            slot = min(open_slots, key=lambda s: len(s.sent))
            entry = self._backlog.popleft()
            try:
                data = pickle.dumps(("job", entry.job), protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:
                self._answer(entry, None, to_error(exc, context=f"job {entry.job.job_id}"))
                continue
            slot.sent.append(entry)
            assert slot.conn is not None
            with contextlib.suppress(OSError):  # it died: the crash handling re-queues the job
                slot.conn.send_bytes(data)

    def _answer(self, entry: _Entry, result: PlanResult | None, error: Error | None,
                started: float | None = None, worker_ms: float = 0.0, worker: str = "") -> None:
        """Record the outcome of an accepted job; the results thread delivers it."""
        self._in_flight -= 1
        self._delivering += 1
        if entry.counted:
            entry.counted = False
            self._versions[entry.job.terrain_version].pending -= 1
            self._retire(entry.job.terrain_version)
        self._local.append(_Answer(entry, result, error,
                                   time.monotonic() if started is None else started,
                                   worker_ms, worker))

    def _retire(self, version: str) -> None:
        v = self._versions.get(version)
        if v is None or version == self._current or v.pending > 0:
            return
        del self._versions[version]
        for slot in self._live():
            self._tell(slot, ("release", version))
        v.release()

    def _abandon(self, message: str, code: ErrorCode = ErrorCode.INTERNAL) -> None:
        entries = list(self._backlog)
        self._backlog.clear()
        for slot in self._slots:
            entries += slot.sent
            slot.sent.clear()
        for e in entries:
            self._answer(e, None, Error(code=code, message=message))
        self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.write(self._wake_w, b"x")

    # -- the results thread ---------------------------------------------------
    def _results_loop(self) -> None:
        while True:
            with self._lock:
                watch: dict[Any, tuple[str, _Slot, BaseProcess]] = {}
                for s in self._live():
                    assert s.proc is not None and s.conn is not None
                    watch[s.conn] = ("conn", s, s.proc)
                    watch[s.proc.sentinel] = ("exit", s, s.proc)
            ready = wait([*watch, self._wake_r])
            with self._lock:
                for obj in ready:
                    if obj == self._wake_r:
                        with contextlib.suppress(BlockingIOError):
                            os.read(self._wake_r, 4096)
                        continue
                    kind, slot, proc = watch[obj]
                    if slot.proc is not proc:  # already handled this round
                        continue
                    # a bounded batch per worker, so a busy one cannot hold the lock
                    if kind == "exit" or not self._receive(slot, 2 * self.window):
                        self._on_exit(slot)
                batch, self._local = self._local, []
                stopping = self._stopping
            for a in batch:  # the route is encoded here, on this thread, out of the lock
                call_done(a.entry.done, outcome_of(
                    a.entry.job, a.result, a.error, submitted=a.entry.submitted,
                    started=a.started, worker_ms=a.worker_ms, worker=a.worker))
            with self._lock:
                self._delivering -= len(batch)
                if not self._in_flight and not self._delivering:
                    self._idle.notify_all()
                if stopping and not self._local:
                    return

    def _receive(self, slot: _Slot, limit: int | None = None) -> bool:
        """Handle the messages waiting from ``slot`` (at most ``limit``); False at EOF."""
        assert slot.conn is not None and slot.proc is not None
        count = 0
        try:
            while (limit is None or count < limit) and slot.conn.poll():
                count += 1
                message = pickle.loads(slot.conn.recv_bytes())
                kind = message[0]
                if kind == "done":
                    _, job_id, result, error, started, worker_ms = message
                    if not slot.sent or slot.sent[0].job.job_id != job_id:
                        (log.debug if self._closing else log.error)(
                            "worker %s answered job %s out of order; dropped",
                            slot.proc.pid, job_id)
                        continue
                    self._answer(slot.sent.popleft(), result, error, started, worker_ms,
                                 f"pid {slot.proc.pid}")
                    self._pump()
                elif kind == "ready":
                    slot.ready, slot.startup_failures = True, 0
                    self._pump()
        except (EOFError, OSError):
            return False
        return True

    def _on_exit(self, slot: _Slot) -> None:
        assert slot.proc is not None and slot.conn is not None
        while self._receive(slot) and slot.conn.poll():  # what it sent before dying
            pass
        proc = slot.proc
        proc.join(1.0)
        slot.conn.close()
        slot.proc = slot.conn = None
        entries = list(slot.sent)
        slot.sent.clear()
        if self._stopping:
            return
        self.restarts += 1
        if not slot.ready:
            slot.startup_failures += 1
        log.warning("planning worker pid %s exited (code %s) with %d jobs in flight; %s",
                    proc.pid, proc.exitcode, len(entries),
                    "giving up the slot" if slot.startup_failures >= _MAX_STARTUP_FAILURES
                    else "restarting")
        if entries:
            entries[0].crashes += 1  # the job it was running
        for e in reversed(entries):
            if e.crashes >= 2:
                self._answer(e, None, Error(code=ErrorCode.INTERNAL,
                                            message="planning worker crashed"))
            else:
                self._backlog.appendleft(e)
        if slot.startup_failures < _MAX_STARTUP_FAILURES:
            try:
                self._spawn(slot)
            except Exception:
                log.exception("could not restart planning worker %d", slot.index)
        self._pump()

    def _teardown(self) -> None:
        """Stop the workers and release everything (no results thread running)."""
        for slot in self._live():
            self._tell(slot, ("stop",))
        deadline = time.monotonic() + _STOP_TIMEOUT_S
        for slot in self._slots:
            if slot.proc is not None:
                slot.proc.join(max(0.0, deadline - time.monotonic()))
                if slot.proc.exitcode is None:
                    log.warning("planning worker pid %s did not stop; killing it",
                                slot.proc.pid)
                    slot.proc.kill()
                    slot.proc.join(1.0)
            if slot.conn is not None:
                slot.conn.close()
            slot.proc = slot.conn = None
        for v in self._versions.values():
            v.release()
        self._versions.clear()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __repr__(self) -> str:
        return (f"ProcessPool(workers={self.workers}, terrain={self._current}, "
                f"in_flight={self._in_flight})")


# -- worker side ----------------------------------------------------------------
def _watchdog(ppid0: int) -> None:
    """Exit when the parent dies: its sentinel (spawn, forkserver) or a ppid change (fork)."""
    parent = mp.parent_process()
    sentinel = parent.sentinel if parent is not None else None
    while True:
        if sentinel is not None:
            if wait([sentinel], timeout=0.5):
                break
        else:
            time.sleep(0.5)
        if os.getppid() != ppid0:
            break
    os._exit(3)


def _attach(maps: dict[str, AttachedTerrain], spec: TerrainSpec) -> None:
    if spec.version in maps:
        return
    try:
        maps[spec.version] = attach(spec)
    except FileNotFoundError:  # retired before this worker got to it: no job will name it
        log.debug("terrain %s already unlinked", spec.version)


def _attach_field(maps: dict[str, AttachedTerrain], fmaps: dict[str, list[mmap.mmap]],
                  spec: FieldSpec) -> None:
    """Keep a shared field with this worker's mapping of its version (if still mapped)."""
    at = maps.get(spec.version)
    if at is None:
        return
    try:
        mm, f = attach_field(spec)
    except FileNotFoundError:  # its version was retired meanwhile
        return
    fields_of(at.terrain).add(f)
    fmaps.setdefault(spec.version, []).append(mm)


def _detach(maps: dict[str, AttachedTerrain], fmaps: dict[str, list[mmap.mmap]],
            version: str) -> None:
    """Drop a version's fields, then unmap them and the version."""
    at = maps.pop(version, None)
    if at is not None and not at.closed:
        at.terrain._derived.pop("fields", None)
    for mm in fmaps.pop(version, []):
        with contextlib.suppress(BufferError):  # else unmapped with the last view
            mm.close()
    if at is not None:
        at.close()


def _run_job(conn: Connection, maps: dict[str, AttachedTerrain], job: PlanJob) -> None:
    """Plan ``job`` and send the result (the parent encodes the route: waypoints cross once)."""
    started = time.monotonic()
    at = maps.get(job.terrain_version)
    result, error = plan_job(at.terrain if at is not None else None, job)
    worker_ms = (time.monotonic() - started) * 1e3
    try:
        data = pickle.dumps(("done", job.job_id, result, error, started, worker_ms),
                            protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:
        data = pickle.dumps(("done", job.job_id, None, to_error(exc), started, worker_ms),
                            protocol=pickle.HIGHEST_PROTOCOL)
    conn.send_bytes(data)


def _worker_main(conn: Connection, specs: list[TerrainSpec], fields: list[FieldSpec]) -> None:
    """A worker process: map the terrain versions and their fields, then plan jobs until
    told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watchdog, args=(os.getppid(),), daemon=True,
                     name="pitdispatch-watchdog").start()
    warm_kernels()
    maps: dict[str, AttachedTerrain] = {}
    fmaps: dict[str, list[mmap.mmap]] = {}
    try:
        for spec in specs:
            _attach(maps, spec)
        for fspec in fields:
            _attach_field(maps, fmaps, fspec)
        _send(conn, ("ready", os.getpid()))
        while True:
            try:
                message = pickle.loads(conn.recv_bytes())
            except EOFError:
                break
            kind = message[0]
            if kind == "job":
                _run_job(conn, maps, message[1])
            elif kind == "terrain":
                _attach(maps, message[1])
            elif kind == "field":
                _attach_field(maps, fmaps, message[1])
            elif kind == "release":
                _detach(maps, fmaps, message[1])
            elif kind == "stop":
                break
    finally:
        for version in list(maps):
            _detach(maps, fmaps, version)
        conn.close()
