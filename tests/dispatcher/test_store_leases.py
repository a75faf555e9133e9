"""Leases, claims and fenced writes on both stores (SQLite in tmp_path, PostgreSQL on the
session's throwaway cluster): the rules of dispatcher.store.leasing, and a schema-1 file
migrated to schema 2.

Lease expiry is tested with short TTLs and waits on the store's own answer (a bounded
poll), never a fixed sleep.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from dispatcher.protocol import HaulTask, Header, Point, TaskState, TaskStatus
from dispatcher.store import STORE_FILE, Fence, Fenced, StoredLeg, TaskStore, open_url
from dispatcher.store import sqlite as store_sqlite

if TYPE_CHECKING:
    from pg_cluster import PgCluster

WAIT_S = 30.0
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def header() -> Header:
    return Header(sender="client", seq=1, stamp=datetime(2026, 1, 1, tzinfo=UTC))


def haul(task_id: str, truck_id: str | None = None) -> HaulTask:
    return HaulTask(header=header(), task_id=task_id, origin=Point(location="shovel"),
                    destination=Point(cell=(4, 2)), truck_id=truck_id)


def status(task_id: str, state: TaskState, truck_id: str | None) -> TaskStatus:
    return TaskStatus(header=header(), task_id=task_id, status=state, truck_id=truck_id)


def leg(route_id: str) -> StoredLeg:
    return StoredLeg(route_id=route_id, leg="haul", revision=1, terrain_version="v1",
                     goal=(1, 1), start=(0, 0), profile="loaded", eta_s=1.0,
                     cells=((0, 0), (1, 1)), message=b"{}")


@pytest.fixture(params=BACKENDS)
def stores(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[[], TaskStore]]:
    """A factory of stores on one new database; all closed after."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / STORE_FILE}"
    else:
        cluster: PgCluster = request.getfixturevalue("pg_cluster")
        url = cluster.create_database()
    opened: list[TaskStore] = []

    def make() -> TaskStore:
        opened.append(open_url(url, tmp_path))
        return opened[-1]

    yield make
    for s in opened:
        s.close()


def wait_expired(store: TaskStore, name: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while any(lease.name == name and lease.live for lease in store.leases()):
        assert time.monotonic() < deadline, f"lease {name} never expired"
        time.sleep(0.02)


# -- leases -------------------------------------------------------------------------------
def test_a_lease_is_one_holders_until_it_expires(stores: Callable[[], TaskStore]) -> None:
    a, b = stores(), stores()
    assert a.acquire_leases("d1", ["truck:t1", "truck:t2"], 60) == {"truck:t1": 1,
                                                                    "truck:t2": 1}
    assert b.acquire_leases("d2", ["truck:t1"], 60) == {}  # held and live
    assert a.acquire_leases("d1", ["truck:t1"], 60) == {"truck:t1": 1}  # its own: same epoch
    assert {(x.name, x.holder, x.epoch) for x in b.leases()} == {
        ("truck:t1", "d1", 1), ("truck:t2", "d1", 1)}
    assert all(0 < x.remaining_s <= 60 for x in b.leases())


def test_an_expired_lease_goes_to_the_next_taker_at_the_next_epoch(
        stores: Callable[[], TaskStore]) -> None:
    a, b = stores(), stores()
    a.acquire_leases("d1", ["truck:t1"], 0.2)
    wait_expired(b, "truck:t1")
    assert a.renew_leases("d1", ["truck:t1"], 60) == set()  # expired: not renewed
    assert b.acquire_leases("d2", ["truck:t1"], 60) == {"truck:t1": 2}
    assert a.acquire_leases("d1", ["truck:t1"], 60) == {}


def test_renew_extends_only_the_holders_live_leases(stores: Callable[[], TaskStore]) -> None:
    a = stores()
    a.acquire_leases("d1", ["dispatcher:d1", "truck:t1"], 60)
    a.acquire_leases("d2", ["truck:t2"], 60)
    assert a.renew_leases("d1", ["dispatcher:d1", "truck:t1", "truck:t2", "truck:t9"],
                          120) == {"dispatcher:d1", "truck:t1"}
    left = {x.name: x.remaining_s for x in a.leases()}
    assert left["truck:t1"] > 60 >= left["truck:t2"]


def test_a_released_lease_is_free_at_once_and_its_epoch_moves_on(
        stores: Callable[[], TaskStore]) -> None:
    a = stores()
    a.acquire_leases("d1", ["truck:t1"], 60)
    a.release_leases("d2", ["truck:t1"])  # not d2's: nothing happens
    assert a.acquire_leases("d2", ["truck:t1"], 60) == {}
    a.release_leases("d1", ["truck:t1"])
    assert a.acquire_leases("d2", ["truck:t1"], 60) == {"truck:t1": 2}


def test_of_racing_takers_exactly_one_gets_each_lease(stores: Callable[[], TaskStore]) -> None:
    takers = [stores() for _ in range(4)]
    names = [f"truck:t{i}" for i in range(20)]
    won: dict[str, list[str]] = {n: [] for n in names}
    barrier = threading.Barrier(len(takers))

    def take(i: int) -> None:
        barrier.wait(timeout=WAIT_S)
        for name in takers[i].acquire_leases(f"d{i}", names, 60):
            won[name].append(f"d{i}")

    threads = [threading.Thread(target=take, args=(i,)) for i in range(len(takers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=WAIT_S)
    assert all(len(w) == 1 for w in won.values()), won
    held = {x.name: x.holder for x in takers[0].leases()}
    assert held == {n: w[0] for n, w in won.items()}


# -- fenced writes --------------------------------------------------------------------------
def test_a_fenced_write_needs_the_task_at_its_epoch_and_the_trucks_lease(
        stores: Callable[[], TaskStore]) -> None:
    s = stores()
    s.add_task(haul("k1"), owner="d1")
    s.acquire_leases("d1", ["truck:t1"], 60)
    s.record_status(status("k1", "assigned", "t1"), fence=Fence("d1", 1, "t1"))
    s.put_leg("k1", leg("k1.haul"), fence=Fence("d1", 1, "t1"))
    with pytest.raises(Fenced, match="d1's at epoch 1"):
        s.record_status(status("k1", "done", "t1"), fence=Fence("d2", 1, "t1"))
    with pytest.raises(Fenced, match="at epoch 1"):
        s.leg_done("k1.haul", fence=Fence("d1", 2, "t1"))
    with pytest.raises(Fenced, match="truck t2's lease is nobody's"):
        s.record_status(status("k1", "assigned", "t2"), fence=Fence("d1", 1, "t2"))
    s.acquire_leases("d2", ["truck:t3"], 60)
    with pytest.raises(Fenced, match="truck t3's lease is d2's"):
        s.put_leg("k1", leg("k1.haul"), fence=Fence("d1", 1, "t3"))
    with pytest.raises(KeyError):
        s.record_status(status("nope", "done", None), fence=Fence("d1", 1, None))
    stored = s.task("k1")
    assert stored is not None and stored.status is not None
    assert (stored.owner, stored.epoch, stored.status.status) == ("d1", 1, "assigned")
    assert not stored.legs[0].done  # the refused leg_done wrote nothing


def test_claims_take_tasks_on_taken_trucks_and_departed_ones_on_none(
        stores: Callable[[], TaskStore]) -> None:
    s = stores()
    s.acquire_leases("d1", ["truck:t1", "truck:t2"], 60)
    for task_id, truck in (("on-t1", "t1"), ("on-t2", "t2"), ("named-t3", "t3")):
        s.add_task(haul(task_id, truck if task_id == "named-t3" else None), owner="d1")
        if truck != "t3":
            s.record_status(status(task_id, "assigned", truck), fence=Fence("d1", 1, truck))
    s.add_task(haul("waiting"), owner="d1")
    s.add_task(haul("live-ones"), owner="d3")
    s.add_task(haul("old"), owner=None)  # from before leases
    s.add_task(haul("finished"), owner="d1")
    s.record_status(status("finished", "done", None), fence=Fence("d1", 1, None))
    s.release_leases("d1", ["truck:t1", "truck:t2"])  # as if expired: d1 is gone
    s.acquire_leases("d2", ["truck:t1"], 60)
    claimed = s.claim_tasks("d2", trucks=["t1"], departed=["d1"])
    assert [(t.task.task_id, t.owner, t.epoch) for t in claimed] == [
        ("on-t1", "d2", 2), ("waiting", "d2", 2), ("old", "d2", 2)]
    assert s.claim_tasks("d4", trucks=[], departed=["d1"]) == []  # nothing left of d1's
    by_id = {t.task.task_id: t for t in s.open_tasks()}
    assert (by_id["on-t2"].owner, by_id["named-t3"].owner, by_id["live-ones"].owner) == (
        "d1", "d1", "d3")  # on trucks nobody has taken yet; a live dispatcher's
    with pytest.raises(Fenced):  # the old owner cannot write what was claimed
        s.record_status(status("waiting", "accepted", None), fence=Fence("d1", 1, None))
    s.record_status(status("on-t1", "in_progress", "t1"), fence=Fence("d2", 2, "t1"))


def test_a_restart_claims_its_own_tasks_at_the_next_epoch(
        stores: Callable[[], TaskStore]) -> None:
    s = stores()
    s.acquire_leases("d1", ["truck:t1"], 60)
    s.add_task(haul("k1"), owner="d1")
    s.record_status(status("k1", "assigned", "t1"), fence=Fence("d1", 1, "t1"))
    s.add_task(haul("k2"), owner="d1")
    claimed = s.claim_tasks("d1", trucks=["t1"], departed=["d1"])
    assert [(t.task.task_id, t.epoch) for t in claimed] == [("k1", 2), ("k2", 2)]
    with pytest.raises(Fenced):  # the process before the restart, had it lived on
        s.record_status(status("k1", "done", "t1"), fence=Fence("d1", 1, "t1"))


# -- the schema -----------------------------------------------------------------------------
def test_a_schema_1_file_is_migrated_and_its_tasks_are_anyones(tmp_path: Path) -> None:
    path = tmp_path / STORE_FILE
    conn = sqlite3.connect(path)
    v1 = store_sqlite._SCHEMA
    for statement in v1:
        conn.execute(statement)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    conn.execute("INSERT INTO tasks (task_id, message, content) VALUES (?, ?, ?)",
                 ("k1", haul("k1").model_dump_json().encode(), haul("k1").content_key()))
    conn.commit()
    conn.close()
    with store_sqlite.SqliteStore(path) as s:
        stored = s.task("k1")
        assert stored is not None and (stored.owner, stored.epoch) == (None, 1)
        assert [t.task.task_id for t in s.claim_tasks("d1", trucks=[], departed=[])] == ["k1"]
    with sqlite3.connect(path) as check:
        assert check.execute("SELECT value FROM meta").fetchone() == (
            str(store_sqlite.SCHEMA_VERSION),)
