"""Faults of the PostgreSQL store's side, with real processes: a ``pitdispatch sim`` fleet
drives over Zenoh throughout (the router is a Python Zenoh session in this process).

1. The PostgreSQL server is restarted mid-shift (``pg_ctl restart -m fast``): every
   connection of the dispatcher is cut; the call that finds its connection lost
   fails, the next one connects again (``dispatcher/store/postgres.py``).
2. Random kills: two ``serve`` on one store (leases of 3 s); with a seeded
   :class:`random.Random`, one of them is killed with SIGKILL at a random moment
   (a random number of tasks done) and started again on the same store after a
   random 1-5 s, two or three times in the shift.

What must hold (issue 11): every task the fleet sent ends done (none failed), no
truck holds two tasks at once, the tonnes delivered are the trips times the
payload, and every truck works again after each fault (none is parked for good).
"""

from __future__ import annotations

import json
import random
import signal
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from cli_child import CliProcess
from shift_checks import StatusLog, assert_shift_complete

from dispatcher.protocol import Keys
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

if TYPE_CHECKING:
    from pg_cluster import PgCluster

START_S = 60.0
SHIFT_WALL_S = 300.0  # 1 h of sim time at 60x is 60 s; generous for a busy machine
DONE_BEFORE = 12  # tasks done before the restart of the server
LEASE_TTL_S = 3.0
KEYS = Keys("mine", "demo")


def _serve(tmp_path: Path, router: str, url: str, name: str, *extra: str) -> CliProcess:
    sp = CliProcess(["serve", "--connect", router, "--store", url, *extra, "-v"],
                    tmp_path / f"{name}.stderr")
    assert sp.wait_line("serving", START_S) is not None, sp.stderr()
    return sp


def _sim(router: str, tmp_path: Path) -> CliProcess:
    return CliProcess(["sim", "--connect", router, "--hours", "1", "--speedup", "60",
                       "--no-progress", "-v", "--out", str(tmp_path / "out")],
                      tmp_path / "sim.stderr")


def _open_tasks(url: str) -> list[tuple[str, str | None, str | None]]:
    """The store's tasks not done or failed: (task id, last status, owner), oldest first.

    For the failure messages: a task stuck in the store is one a truck waits on.
    """
    import psycopg

    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT task_id, status, owner FROM tasks WHERE status IS NULL "
                            "OR status NOT IN ('done', 'failed') ORDER BY seq").fetchall()
    return [(str(t), s, o) for t, s, o in rows]


def _assert_shift_complete(report: dict[str, Any], log: StatusLog, url: str) -> None:
    try:
        assert_shift_complete(report, log)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\nopen tasks in the store at the end (task, status, "
                             f"owner): {_open_tasks(url)}") from None


def _report(tmp_path: Path) -> dict[str, Any]:
    report: dict[str, Any] = json.loads((tmp_path / "out" / "report.json").read_text())
    return report


@pytest.mark.postgres
def test_a_restart_of_the_postgresql_server_mid_shift(
        tmp_path: Path, zenoh_router: str, pg_cluster: PgCluster) -> None:
    url = pg_cluster.create_database()
    serve = _serve(tmp_path, zenoh_router, url, "serve")
    log = StatusLog()
    watcher = ZenohBus(client_config([zenoh_router], connect_timeout_s=START_S))
    sim = None
    try:
        watcher.subscribe(KEYS.task_status_all(), log.on_status)
        sim = _sim(zenoh_router, tmp_path)
        assert log.wait(lambda: len(log.done_by) >= DONE_BEFORE, SHIFT_WALL_S), sim.stderr()
        pg_cluster.restart()
        assert sim.proc.wait(timeout=SHIFT_WALL_S) == 0, sim.stderr()
        report = _report(tmp_path)
    finally:
        watcher.close()
        if sim is not None and sim.proc.poll() is None:
            sim.stop(sig=signal.SIGKILL)
        code = serve.stop()
    log_text = serve.stderr_path.read_text(errors="replace")
    assert code == 0, log_text[-4000:]
    # the restart was seen (and got over): a lost connection, then a new one
    assert "the connection was lost; connecting again" in log_text, log_text[-4000:]
    _assert_shift_complete(report, log, url)


KILL_SEEDS = (11, 29)


@pytest.mark.postgres
@pytest.mark.parametrize("seed", KILL_SEEDS)
def test_random_kill_9_and_restart_of_either_of_two_dispatchers_on_one_store(
        tmp_path: Path, zenoh_router: str, pg_cluster: PgCluster, seed: int) -> None:
    rng = random.Random(seed)
    url = pg_cluster.create_database()
    runs = {d: 0 for d in ("d1", "d2")}

    def serve(d: str) -> CliProcess:
        runs[d] += 1
        return _serve(tmp_path, zenoh_router, url, f"{d}-{runs[d]}", "--dispatcher-id", d,
                      "--lease-ttl", str(LEASE_TTL_S))

    live = {d: serve(d) for d in runs}
    # when (tasks done) and whom to kill, and how long it stays down: all from the seed
    kills = rng.choice((2, 3))
    at_done = sorted(rng.sample(range(6, 26, 4), kills))
    plan = [(n, rng.choice(sorted(runs)), rng.uniform(1.0, 5.0)) for n in at_done]
    log = StatusLog()
    watcher = ZenohBus(client_config([zenoh_router], connect_timeout_s=START_S))
    sim = None
    try:
        watcher.subscribe(KEYS.task_status_all(), log.on_status)
        sim = _sim(zenoh_router, tmp_path)
        for n, victim, down_s in plan:
            def reached(n: int = n) -> bool:
                return len(log.done_by) >= n

            assert log.wait(reached, SHIFT_WALL_S), (plan, sim.stderr())
            live[victim].proc.kill()
            assert live[victim].stop(timeout=START_S) == -signal.SIGKILL
            time.sleep(down_s)  # the fault itself: how long this dispatcher stays dead
            live[victim] = serve(victim)
        assert sim.proc.wait(timeout=SHIFT_WALL_S) == 0, (plan, sim.stderr())
        report = _report(tmp_path)
    finally:
        watcher.close()
        if sim is not None and sim.proc.poll() is None:
            sim.stop(sig=signal.SIGKILL)
        codes = {d: sp.stop() for d, sp in live.items()}
    assert codes == {"d1": 0, "d2": 0}, [sp.stderr() for sp in live.values()]
    _assert_shift_complete(report, log, url)
