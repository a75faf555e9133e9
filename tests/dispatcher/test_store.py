"""The task stores on real databases: round trips, upserts, open tasks, a kill -9, races, refusals.

The contract tests run on both backends (``store_factory``): SQLite in
``tmp_path`` and PostgreSQL on the session's throwaway cluster, a new database
each test (``postgres`` tests, deselected with one summary line when PostgreSQL
is not installed: tests/conftest.py). The file format, bad files and the query
plans are each backend's own tests.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Point,
    Region,
    TaskState,
    TaskStatus,
    TerrainOp,
    TerrainUpdate,
    encode,
)
from dispatcher.store import (
    STORE_FILE,
    PostgresStore,
    SqliteStore,
    StoredLeg,
    StoreError,
    TaskStore,
    open_store,
    open_url,
    terrain_digest,
)
from dispatcher.store import rows as store_rows
from dispatcher.store import sqlite as store_sqlite

if TYPE_CHECKING:
    from pg_cluster import PgCluster

WAIT_S = 60.0  # a bound on every wait; the waits themselves take milliseconds
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def header(seq: int = 0) -> Header:
    return Header(sender="client", seq=seq, stamp=datetime(2026, 1, 1, 12, 0, seq, tzinfo=UTC))


def haul(task_id: str, payload_t: float = 200.0) -> HaulTask:
    return HaulTask(header=header(), task_id=task_id, origin=Point(location="shovel"),
                    destination=Point(cell=(40, 12)), payload_t=payload_t, priority=5)


def status(task_id: str, state: TaskState, seq: int = 1) -> TaskStatus:
    error = Error(code=ErrorCode.UNREACHABLE, message="no route") if state == "failed" else None
    return TaskStatus(header=header(seq), task_id=task_id, status=state, truck_id="truck1",
                      route_ids=(f"{task_id}.to_origin", f"{task_id}.haul"), eta_s=12.5,
                      error=error)


def leg(route_id: str, kind: str = "haul", revision: int = 1, done: bool = False) -> StoredLeg:
    cells = tuple((c, 3 * c % 7) for c in range(revision, revision + 50))
    return StoredLeg(route_id=route_id, leg=kind, revision=revision, terrain_version="v1-abc",
                     goal=cells[-1], start=cells[0], profile="loaded", eta_s=31.25 * revision,
                     cells=cells, message=b'{"route_id": "%s", "revision": %d}'
                     % (route_id.encode(), revision), done=done)


@dataclass
class StoreFactory:
    """Opens stores on one database (``url``: ``sqlite:///...`` or ``postgresql://...``)."""

    url: str
    data_dir: Path
    opened: list[TaskStore] = field(default_factory=list)

    def __call__(self) -> TaskStore:
        store = open_url(self.url, self.data_dir)
        self.opened.append(store)
        return store


@pytest.fixture(params=BACKENDS)
def store_factory(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[StoreFactory]:
    """A factory of stores on a new, empty database of each backend; all closed after."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / STORE_FILE}"
    else:
        cluster: PgCluster = request.getfixturevalue("pg_cluster")
        url = cluster.create_database()
    factory = StoreFactory(url, tmp_path / "unused")
    yield factory
    for s in factory.opened:
        s.close()


@pytest.fixture
def store(store_factory: StoreFactory) -> TaskStore:
    return store_factory()


@pytest.fixture
def sqlite_store(tmp_path: Path) -> Iterator[SqliteStore]:
    with open_store(tmp_path / "data") as s:
        yield s


# -- tasks and statuses -------------------------------------------------------------------
def test_open_store_makes_the_directory_and_names_the_file(tmp_path: Path) -> None:
    with open_store(tmp_path / "a" / "b") as s:
        assert s.path == tmp_path / "a" / "b" / STORE_FILE
    assert (tmp_path / "a" / "b" / "pitdispatch.sqlite3").is_file()


def test_a_task_round_trips_and_a_repeat_changes_nothing(store: TaskStore) -> None:
    task = haul("t1")
    assert store.add_task(task) is None
    stored = store.task("t1")
    assert stored is not None
    assert stored.task == task and stored.content == task.content_key()
    assert (stored.status, stored.hauled, stored.legs) == (None, False, ())
    store.record_status(status("t1", "accepted"))
    before = store.task("t1")

    repeat = haul("t1", payload_t=999.0)  # same id, other content: the caller's conflict
    again = store.add_task(repeat)
    assert again == before
    assert again is not None and again.content != repeat.content_key()
    assert store.task("t1") == before
    assert store.add_task(haul("t1")) == before  # a harmless repeat: equal content
    assert store.task("missing") is None


def test_statuses_in_order_with_the_latest_and_hauled(store: TaskStore) -> None:
    store.add_task(haul("t1"))
    states: list[TaskState] = ["accepted", "planned", "assigned", "in_progress"]
    sent = [status("t1", s, seq) for seq, s in enumerate(states, 1)]
    for i, st in enumerate(sent):
        store.record_status(st, hauled=True if i == 2 else None)
    assert store.history("t1") == sent
    stored = store.task("t1")
    assert stored is not None and stored.status == sent[-1] and stored.hauled  # None kept it
    store.record_status(status("t1", "in_progress", 9), hauled=False)
    stored = store.task("t1")
    assert stored is not None and not stored.hauled
    assert store.history("missing") == []


def test_a_status_for_an_unknown_task_is_a_key_error(store: TaskStore) -> None:
    with pytest.raises(KeyError):
        store.record_status(status("nope", "accepted"))
    assert store.history("nope") == []


def test_a_failed_status_keeps_its_error(store: TaskStore) -> None:
    store.add_task(haul("t1"))
    failed = status("t1", "failed")
    store.record_status(failed)
    stored = store.task("t1")
    assert stored is not None and stored.status == failed
    assert stored.status.error is not None and stored.status.error.code == ErrorCode.UNREACHABLE


# -- legs -----------------------------------------------------------------------------------
def test_legs_upsert_by_route_id_in_leg_order(store: TaskStore) -> None:
    store.add_task(haul("t1"))
    store.put_leg("t1", leg("t1.haul", "haul", revision=1))
    store.put_leg("t1", leg("t1.to_origin", "to_origin", revision=1))
    replacement = leg("t1.haul", "haul", revision=2)
    store.put_leg("t1", replacement)
    stored = store.task("t1")
    assert stored is not None
    assert [lg.route_id for lg in stored.legs] == ["t1.to_origin", "t1.haul"]
    assert stored.legs[1] == replacement  # cells, message bytes, floats: exactly
    assert stored.legs[1].cells == replacement.cells and stored.legs[1].revision == 2

    store.leg_done("t1.to_origin")
    stored = store.task("t1")
    assert stored is not None and [lg.done for lg in stored.legs] == [True, False]
    with pytest.raises(KeyError):
        store.leg_done("t1.nope")


def test_a_leg_needs_its_task_and_keeps_it(store: TaskStore) -> None:
    with pytest.raises(KeyError):
        store.put_leg("nope", leg("nope.haul"))
    store.add_task(haul("t1"))
    store.add_task(haul("t2"))
    store.put_leg("t1", leg("t1.haul"))
    with pytest.raises(ValueError, match="t1"):
        store.put_leg("t2", leg("t1.haul", revision=2))
    stored = store.task("t1")
    assert stored is not None and stored.legs == (leg("t1.haul"),)
    with pytest.raises(ValueError, match="leg"):
        leg("t1.x", kind="return")


def test_cells_blob_is_little_endian_int32_pairs() -> None:
    cells = ((0, 0), (1, -2), (2**31 - 1, 7))
    blob = store_rows.cells_blob(cells)
    assert len(blob) == 8 * len(cells) and blob[8:16] == b"\x01\0\0\0\xfe\xff\xff\xff"
    assert store_rows.blob_cells(blob) == cells
    assert store_rows.blob_cells(store_rows.cells_blob(())) == ()


# -- open tasks ------------------------------------------------------------------------------
def test_open_tasks_exclude_done_and_failed_oldest_first(store: TaskStore) -> None:
    for task_id in ("t3", "t1", "t2", "t4", "t5"):  # arrival order, not id order
        store.add_task(haul(task_id))
    store.record_status(status("t1", "done"))
    store.record_status(status("t2", "in_progress"))
    store.record_status(status("t4", "failed"))
    store.put_leg("t2", leg("t2.haul"))
    store.put_leg("t1", leg("t1.haul"))
    opened = store.open_tasks()
    assert [t.task.task_id for t in opened] == ["t3", "t2", "t5"]
    assert opened[1].legs == (leg("t2.haul"),) and opened[1].status == status("t2", "in_progress")
    store.record_status(status("t3", "done"))
    assert [t.task.task_id for t in store.open_tasks()] == ["t2", "t5"]


def test_open_tasks_read_only_open_rows(sqlite_store: SqliteStore) -> None:
    conn = sqlite3.connect(sqlite_store.path)
    try:
        for sql in (store_sqlite._TASK_SQL, store_sqlite._LEG_SQL):
            plan = conn.execute("EXPLAIN QUERY PLAN " + sql.format(where=store_sqlite.OPEN))
            details = [row[3] for row in plan]
            assert any("USING INDEX tasks_open" in d for d in details), details
            assert not any(d.startswith("SCAN l") for d in details), details
    finally:
        conn.close()


# -- terrain ----------------------------------------------------------------------------------
def test_terrain_updates_in_seq_order_after_a_seq(store: TaskStore) -> None:
    updates = [TerrainUpdate(update_id=f"u{i}", ops=(
        TerrainOp(op="block", region=Region(rect=(i, 0, i + 2, 3))),
        TerrainOp(op="add_z", region=Region(polygon=((0, 0), (4, 0), (2, 3.5))), z_m=-1.5)))
        for i in range(3)]
    seqs = [store.add_terrain_update(u, f"v{i}", f"v{i + 1}") for i, u in enumerate(updates)]
    assert seqs == [1, 2, 3]
    stored = store.terrain_updates()
    assert [(s.seq, s.update, s.version_before, s.version_after) for s in stored] == [
        (i + 1, u, f"v{i}", f"v{i + 1}") for i, u in enumerate(updates)]
    assert [s.seq for s in store.terrain_updates(after_seq=1)] == [2, 3]
    assert store.terrain_updates(after_seq=3) == []


def test_the_terrain_log_is_one_chain_and_an_update_is_logged_once(
        store_factory: StoreFactory) -> None:
    one, two = store_factory(), store_factory()  # two dispatchers on one store

    def update(uid: str) -> TerrainUpdate:
        return TerrainUpdate(update_id=uid, ops=(
            TerrainOp(op="block", region=Region(rect=(0, 0, 2, 2))),))

    u1, u2, u3 = update("u1"), update("u2"), update("u3")
    results = _in_threads(2, lambda i: (one, two)[i].add_terrain_update(u1, "v0", "v1"))
    assert set(results.values()) == {1}  # both applied u1: logged once
    assert [(u.seq, u.version_after, u.digest) for u in one.terrain_updates()] == [
        (1, "v1", terrain_digest(u1))]
    assert two.add_terrain_update(u1, "v5", "v6") == 1  # the same message, wherever applied
    assert one.add_terrain_update(u2, "v0", "v2") is None  # on v0, but the log is at v1
    assert one.add_terrain_update(u2, "v1", "v2") == 2
    assert two.add_terrain_update(u3, "v1", "v3") is None  # two had not caught up
    assert [u.update for u in two.terrain_updates(after_seq=1)] == [u2]
    assert two.add_terrain_update(u3, "v2", "v3") == 3
    assert [(u.version_before, u.version_after) for u in one.terrain_updates()] == [
        ("v0", "v1"), ("v1", "v2"), ("v2", "v3")]


# -- durability, concurrency ------------------------------------------------------------------
_CHILD = """
import os, signal, sys
from dispatcher.protocol import HaulTask, TaskStatus, decode
from dispatcher.store import open_url
store = open_url(os.environ["PITDISPATCH_TEST_STORE"], "unused")
store.add_task(decode(HaulTask, sys.argv[1]))
store.record_status(decode(TaskStatus, sys.argv[2]), hauled=True)
print("written", flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_what_was_written_survives_a_kill_9(store_factory: StoreFactory) -> None:
    task, st = haul("t1"), status("t1", "assigned")
    child = subprocess.run([sys.executable, "-c", _CHILD, encode(task).decode(),
                            encode(st).decode()], capture_output=True, text=True,
                           timeout=WAIT_S, stdin=subprocess.DEVNULL,
                           env={**os.environ, "PITDISPATCH_TEST_STORE": store_factory.url})
    assert child.returncode == -signal.SIGKILL, child.stderr
    assert child.stdout == "written\n"
    s = store_factory()
    stored = s.task("t1")
    assert stored is not None and stored.task == task
    assert stored.status == st and stored.hauled
    assert s.history("t1") == [st]


def _in_threads(n: int, work: Callable[[int], object]) -> dict[int, object]:
    """``work(i)`` for i < n, each on its own thread, started together; their results."""
    barrier = threading.Barrier(n, timeout=WAIT_S)
    results: dict[int, object] = {}

    def run(i: int) -> None:
        barrier.wait()
        try:
            results[i] = work(i)
        except Exception as exc:  # handed to the test, which fails on it
            results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert not any(t.is_alive() for t in threads)
    return results


@pytest.mark.parametrize("shared", [True, False], ids=["one store", "a store each"])
def test_two_threads_adding_one_task_one_wins(store_factory: StoreFactory,
                                              shared: bool) -> None:
    stores = [store_factory()] * 2 if shared else [store_factory(), store_factory()]
    results = _in_threads(2, lambda i: stores[i].add_task(haul("t1", payload_t=float(i))))
    assert len(results) == 2
    winners = [i for i, r in results.items() if r is None]
    assert len(winners) == 1, results
    stored = stores[0].task("t1")
    assert stored is not None and stored.task.payload_t == float(winners[0])
    assert results[1 - winners[0]] == stored


def test_stores_opening_a_new_database_at_once_all_open_it(store_factory: StoreFactory) -> None:
    results = _in_threads(4, lambda i: store_factory())
    assert all(isinstance(r, TaskStore) for r in results.values()), results
    stores = [r for r in results.values() if isinstance(r, TaskStore)]
    assert stores[0].add_task(haul("t1")) is None
    assert all(s.task("t1") is not None for s in stores)


def test_two_stores_on_one_database_see_each_others_writes(
        store_factory: StoreFactory) -> None:
    a, b = store_factory(), store_factory()
    assert a.add_task(haul("t1")) is None
    assert b.add_task(haul("t1")) == a.task("t1")
    b.record_status(status("t1", "planned"))
    b.put_leg("t1", leg("t1.haul"))
    a.add_terrain_update(TerrainUpdate(update_id="u1", ops=(
        TerrainOp(op="unblock", region=Region(rect=(0, 0, 1, 1))),)), "v1", "v2")
    stored = a.task("t1")
    assert stored is not None and stored.status == status("t1", "planned")
    assert stored.legs == (leg("t1.haul"),)
    assert [u.seq for u in b.terrain_updates()] == [1]
    a.add_task(haul("t2"))
    with pytest.raises(ValueError, match="t1"):  # b's leg: a sees whose it is
        a.put_leg("t2", leg("t1.haul", revision=2))


def test_a_closed_store_refuses_calls(store_factory: StoreFactory) -> None:
    s = store_factory()
    s.close()
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.task("t1")


# -- files that are not stores --------------------------------------------------------------
def test_a_file_that_is_not_a_store_is_refused(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILE
    path.write_bytes(b"this is not a database\0" * 200)
    with pytest.raises(StoreError, match=re.escape(str(path))):
        SqliteStore(path)


def test_another_sqlite_database_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE things (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="not a pitdispatch store"):
        SqliteStore(path)


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILE
    SqliteStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'",
                 (str(store_sqlite.SCHEMA_VERSION + 1),))
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=re.escape(str(path)) + ".*newer"):
        SqliteStore(path)


def test_a_data_dir_that_cannot_be_made_is_refused(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the directory should be")
    with pytest.raises(StoreError, match=re.escape(str(blocker / "data"))):
        open_store(blocker / "data")
    with pytest.raises(StoreError, match=re.escape(str(blocker))):
        SqliteStore(blocker / STORE_FILE)


# -- PostgreSQL: its own refusals, plans and connections -------------------------------------
def _no_secret(exc: BaseException, secret: str) -> None:
    """No exception of the chain a traceback would print has ``secret`` in its message or repr."""
    chain: list[BaseException] = []
    seen: BaseException | None = exc
    while seen is not None and len(chain) < 10:
        chain.append(seen)
        seen = seen.__cause__ or (None if seen.__suppress_context__ else seen.__context__)
    for e in chain:
        printed = "".join(traceback.format_exception_only(e))
        assert secret not in printed and secret not in repr(e), printed


@pytest.mark.postgres
def test_postgres_creates_its_schema_once_and_logs_no_password(
        pg_cluster: PgCluster, caplog: pytest.LogCaptureFixture) -> None:
    url = pg_cluster.create_database()
    names = []
    with caplog.at_level(logging.DEBUG, logger="dispatcher.store"):
        for _ in range(2):
            with open_url(url, "unused") as s:
                assert isinstance(s, PostgresStore)
                names += [s.url, repr(s)]
    assert names[0] == url.replace(f":{pg_cluster.password}@", "@")
    assert not any(pg_cluster.password in name for name in names)
    created = [r for r in caplog.records if r.getMessage().startswith("created the store")]
    assert len(created) == 1 and names[0] in created[0].getMessage()
    assert pg_cluster.password not in caplog.text


@pytest.mark.postgres
def test_postgres_refuses_a_newer_schema_naming_the_server(pg_cluster: PgCluster) -> None:
    import psycopg

    from dispatcher.store import postgres as store_postgres

    url = pg_cluster.create_database()
    PostgresStore(url).close()
    with psycopg.connect(url) as conn:
        conn.execute("UPDATE meta SET value = %s WHERE key = 'schema_version'",
                     (str(store_postgres.SCHEMA_VERSION + 1),))
    with pytest.raises(StoreError, match=re.escape(store_postgres.display_url(url)) + ".*newer"
                       ) as info:
        PostgresStore(url)
    _no_secret(info.value, pg_cluster.password)


@pytest.mark.postgres
def test_postgres_refuses_a_database_of_something_else(pg_cluster: PgCluster) -> None:
    import psycopg

    url = pg_cluster.create_database()
    with psycopg.connect(url) as conn:
        conn.execute("CREATE TABLE things (x integer)")
    with pytest.raises(StoreError, match="not a pitdispatch store") as info:
        PostgresStore(url)
    _no_secret(info.value, pg_cluster.password)


@pytest.mark.postgres
def test_postgres_refuses_a_wrong_password_without_saying_it(pg_cluster: PgCluster) -> None:
    wrong = "Wr0ng-pa55word"
    url = pg_cluster.url("postgres").replace(pg_cluster.password, wrong)
    with pytest.raises(StoreError, match="password authentication failed") as info:
        open_url(url, "unused")
    assert f"postgresql://{pg_cluster.user}@127.0.0.1:{pg_cluster.port}/postgres" in str(
        info.value)
    _no_secret(info.value, wrong)


def test_postgres_refused_connection_names_the_server_not_the_password(
        free_port: Callable[[], int]) -> None:
    port = free_port()  # nothing listens there
    with pytest.raises(StoreError, match=f"127.0.0.1:{port}/mine.*refused") as info:
        open_url(f"postgres://disp:s3cret-Pw@127.0.0.1:{port}/mine", "unused")
    _no_secret(info.value, "s3cret-Pw")


@pytest.mark.parametrize("url", [
    "postgresql://disp:s3cret%ZZ@127.0.0.1/mine",  # a bad percent escape: libpq quotes it
    "postgresql://disp:s3cret-Pw@[::1/mine",  # libpq quotes the whole URL
    "postgresql://disp:s3cret-Pw@127.0.0.1:notaport/mine",
    "postgresql://disp@127.0.0.1/mine?bogus=1&password=s3cret-Pw",
    "mysql://disp:s3cret-Pw@127.0.0.1/mine",
], ids=["bad escape", "bad host", "bad port", "bad parameter", "another scheme"])
def test_a_bad_store_url_is_refused_without_its_password(url: str) -> None:
    with pytest.raises(StoreError) as info:
        open_url(url, "unused")
    _no_secret(info.value, "s3cret")


@pytest.mark.postgres
def test_postgres_reconnects_after_a_lost_connection(pg_cluster: PgCluster) -> None:
    import psycopg

    s = PostgresStore(pg_cluster.create_database())
    try:
        assert s.add_task(haul("t1")) is None
        with psycopg.connect(pg_cluster.url(), autocommit=True) as admin:
            ended = admin.execute(  # waits until that backend is gone
                "SELECT pg_terminate_backend(pid, %s) FROM pg_stat_activity "
                "WHERE datname = %s AND pid <> pg_backend_pid()",
                (int(WAIT_S * 1000), s.url.rsplit("/", 1)[1])).fetchall()
        assert ended == [(True,)]
        with pytest.raises(StoreError, match=re.escape(s.url)):
            s.task("t1")  # the call that finds the connection lost fails
        stored = s.task("t1")  # the next one connects again
        assert stored is not None and stored.task == haul("t1")
    finally:
        s.close()


@pytest.mark.postgres
def test_postgres_open_tasks_read_only_open_rows(pg_cluster: PgCluster) -> None:
    import psycopg

    from dispatcher.store import postgres as store_postgres

    url = pg_cluster.create_database()
    with PostgresStore(url) as s:
        for i in range(3):
            s.add_task(haul(f"open{i}"))
            s.put_leg(f"open{i}", leg(f"open{i}.haul"))
    with psycopg.connect(url, autocommit=True) as conn:  # 5,000 finished: a status, two legs
        conn.execute("INSERT INTO tasks (task_id, message, content, status) "
                     "SELECT 'd' || i, '', '', 'done' FROM generate_series(1, 5000) i")
        conn.execute("INSERT INTO legs (route_id, task_id, leg, revision, terrain_version, "
                     "goal_col, goal_row, start_col, start_row, profile, eta_s, cells, message) "
                     "SELECT task_id || '.' || k, task_id, k, 1, 'v', 0, 0, 0, 0, 'p', 1, '', '' "
                     "FROM tasks, unnest(ARRAY['to_origin', 'haul']) k WHERE status = 'done'")
        conn.execute("INSERT INTO statuses (task_id, message) "
                     "SELECT task_id, '' FROM tasks WHERE status = 'done'")
        conn.execute("UPDATE tasks t SET last_status = s.seq FROM statuses s "
                     "WHERE s.task_id = t.task_id")
        conn.execute("ANALYZE")
        for sql, lookup in ((store_postgres._TASK_SQL, "statuses_pkey"),
                            (store_postgres._LEG_SQL, "legs_task")):
            plan = "\n".join(row[0] for row in conn.execute(
                "EXPLAIN " + sql.format(where=store_postgres.OPEN)))
            assert "using tasks_open on tasks t" in plan and "Seq Scan" not in plan, plan
            assert lookup in plan, plan
