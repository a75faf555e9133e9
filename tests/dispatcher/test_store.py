"""The SQLite store on real files: round trips, upserts, open tasks, a kill -9, races, bad files."""

from __future__ import annotations

import re
import signal
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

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
from dispatcher.store import STORE_FILE, SqliteStore, StoredLeg, StoreError, open_store
from dispatcher.store import sqlite as store_sqlite

WAIT_S = 60.0  # a bound on every wait; the waits themselves take milliseconds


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


@pytest.fixture
def store(tmp_path: Path) -> Iterator[SqliteStore]:
    with open_store(tmp_path / "data") as s:
        yield s


# -- tasks and statuses -------------------------------------------------------------------
def test_open_store_makes_the_directory_and_names_the_file(tmp_path: Path) -> None:
    with open_store(tmp_path / "a" / "b") as s:
        assert s.path == tmp_path / "a" / "b" / STORE_FILE
    assert (tmp_path / "a" / "b" / "pitdispatch.sqlite3").is_file()


def test_a_task_round_trips_and_a_repeat_changes_nothing(store: SqliteStore) -> None:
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


def test_statuses_in_order_with_the_latest_and_hauled(store: SqliteStore) -> None:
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


def test_a_status_for_an_unknown_task_is_a_key_error(store: SqliteStore) -> None:
    with pytest.raises(KeyError):
        store.record_status(status("nope", "accepted"))
    assert store.history("nope") == []


def test_a_failed_status_keeps_its_error(store: SqliteStore) -> None:
    store.add_task(haul("t1"))
    failed = status("t1", "failed")
    store.record_status(failed)
    stored = store.task("t1")
    assert stored is not None and stored.status == failed
    assert stored.status.error is not None and stored.status.error.code == ErrorCode.UNREACHABLE


# -- legs -----------------------------------------------------------------------------------
def test_legs_upsert_by_route_id_in_leg_order(store: SqliteStore) -> None:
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


def test_a_leg_needs_its_task_and_keeps_it(store: SqliteStore) -> None:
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
    blob = store_sqlite.cells_blob(cells)
    assert len(blob) == 8 * len(cells) and blob[8:16] == b"\x01\0\0\0\xfe\xff\xff\xff"
    assert store_sqlite.blob_cells(blob) == cells
    assert store_sqlite.blob_cells(store_sqlite.cells_blob(())) == ()


# -- open tasks ------------------------------------------------------------------------------
def test_open_tasks_exclude_done_and_failed_oldest_first(store: SqliteStore) -> None:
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


def test_open_tasks_read_only_open_rows(store: SqliteStore) -> None:
    conn = sqlite3.connect(store.path)
    try:
        for sql in (store_sqlite._TASK_SQL, store_sqlite._LEG_SQL):
            plan = conn.execute("EXPLAIN QUERY PLAN " + sql.format(where=store_sqlite._OPEN))
            details = [row[3] for row in plan]
            assert any("USING INDEX tasks_open" in d for d in details), details
            assert not any(d.startswith("SCAN l") for d in details), details
    finally:
        conn.close()


# -- terrain ----------------------------------------------------------------------------------
def test_terrain_updates_in_seq_order_after_a_seq(store: SqliteStore) -> None:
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


# -- durability, concurrency ------------------------------------------------------------------
_CHILD = """
import os, signal, sys
from dispatcher.protocol import HaulTask, TaskStatus, decode
from dispatcher.store import SqliteStore
store = SqliteStore(sys.argv[1])
store.add_task(decode(HaulTask, sys.argv[2]))
store.record_status(decode(TaskStatus, sys.argv[3]), hauled=True)
print("written", flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_what_was_written_survives_a_kill_9(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILE
    task, st = haul("t1"), status("t1", "assigned")
    child = subprocess.run([sys.executable, "-c", _CHILD, str(path), encode(task).decode(),
                            encode(st).decode()], capture_output=True, text=True,
                           timeout=WAIT_S, stdin=subprocess.DEVNULL)
    assert child.returncode == -signal.SIGKILL, child.stderr
    assert child.stdout == "written\n"
    with SqliteStore(path) as s:
        stored = s.task("t1")
        assert stored is not None and stored.task == task
        assert stored.status == st and stored.hauled
        assert s.history("t1") == [st]


@pytest.mark.parametrize("shared", [True, False], ids=["one store", "a store each"])
def test_two_threads_adding_one_task_one_wins(tmp_path: Path, shared: bool) -> None:
    path = tmp_path / STORE_FILE
    stores = [SqliteStore(path)] * 2 if shared else [SqliteStore(path), SqliteStore(path)]
    barrier = threading.Barrier(2, timeout=WAIT_S)
    results: dict[int, object] = {}

    def add(i: int) -> None:
        barrier.wait()
        results[i] = stores[i].add_task(haul("t1", payload_t=float(i)))

    threads = [threading.Thread(target=add, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    try:
        assert not any(t.is_alive() for t in threads) and len(results) == 2
        winners = [i for i, r in results.items() if r is None]
        assert len(winners) == 1
        stored = stores[0].task("t1")
        assert stored is not None and stored.task.payload_t == float(winners[0])
        assert results[1 - winners[0]] == stored
    finally:
        for s in stores:
            s.close()


def test_two_stores_on_one_file_see_each_others_writes(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILE
    with SqliteStore(path) as a, SqliteStore(path) as b:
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


def test_a_closed_store_refuses_calls(tmp_path: Path) -> None:
    s = SqliteStore(tmp_path / STORE_FILE)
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
