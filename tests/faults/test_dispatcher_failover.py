"""Faults with real processes: two ``pitdispatch serve`` on one PostgreSQL store, one
killed with SIGKILL mid-shift; a ``pitdispatch sim`` fleet drives over Zenoh throughout
(the router is a Python Zenoh session in this process, so it outlives both).

What must hold (issue 11): the survivor takes over the dead one's trucks and open tasks
once its leases expire; every task the fleet sent ends done (none failed), no truck holds
two tasks at once, the tonnes delivered are the trips times the payload, and every truck
works again after the kill.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from cli_child import CliProcess
from shift_checks import StatusLog, assert_shift_complete

from dispatcher.protocol import Keys
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

if TYPE_CHECKING:
    from pg_cluster import PgCluster

START_S = 60.0
SHIFT_WALL_S = 300.0  # 1 h of sim time at 60x is 60 s; generous for a busy machine
LEASE_TTL_S = 3.0
KEYS = Keys("mine", "demo")


@pytest.mark.postgres
def test_kill_9_of_one_of_two_dispatchers_on_one_store_mid_shift(
        tmp_path: Path, zenoh_router: str, pg_cluster: PgCluster) -> None:
    url = pg_cluster.create_database()

    def serve(d: str) -> CliProcess:
        sp = CliProcess(["serve", "--connect", zenoh_router, "--store", url, "--dispatcher-id",
                         d, "--lease-ttl", str(LEASE_TTL_S), "-v"], tmp_path / f"{d}.stderr")
        assert sp.wait_line("serving", START_S) is not None, sp.stderr()
        return sp

    d1, d2 = serve("d1"), serve("d2")
    log = StatusLog()
    watcher = ZenohBus(client_config([zenoh_router], connect_timeout_s=START_S))
    sim = None
    try:
        watcher.subscribe(KEYS.task_status_all(), log.on_status)
        sim = CliProcess(["sim", "--connect", zenoh_router, "--hours", "1", "--speedup", "60",
                          "--no-progress", "-v", "--out", str(tmp_path / "out")],
                         tmp_path / "sim.stderr")
        # work done by both before the kill
        assert log.wait(lambda: len(log.done_by) >= 12 and set(log.done_by.values()) ==
                        {"d1", "d2"}, SHIFT_WALL_S), (log.done_by, sim.stderr())
        with log.cond:
            before = len(log.done_by)
        d1.proc.kill()
        assert d1.stop(timeout=START_S) == -signal.SIGKILL
        assert sim.proc.wait(timeout=SHIFT_WALL_S) == 0, sim.stderr()
        report = json.loads((tmp_path / "out" / "report.json").read_text())
    finally:
        watcher.close()
        if sim is not None and sim.proc.poll() is None:
            sim.stop(sig=signal.SIGKILL)
        if d1.proc.poll() is None:
            d1.stop(sig=signal.SIGKILL)
        code = d2.stop()
    survivor = d2.stderr_path.read_text(errors="replace")
    assert code == 0, survivor[-4000:]
    assert "took the leases of" in survivor and "claimed" in survivor, survivor[-4000:]
    with log.cond:
        after = {t: d for t, d in list(log.done_by.items())[before:]}
    # after the kill, the survivor (d1's last few may have been on the wire at the kill)
    assert list(after.values()).count("d2") >= 12, after
    assert list(after.values()).count("d1") <= 3, after
    assert_shift_complete(report, log)
