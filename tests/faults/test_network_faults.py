"""Network faults with real processes, a ``pitdispatch sim`` fleet driving over Zenoh throughout.

1. The router (a child process of its own, ``zenoh_router_child.py``, so it can be
   killed; not the dispatcher) is killed with SIGKILL mid-shift and started again
   on the same port: the dispatcher (``serve --connect``) and the sim reconnect.
2. Only the dispatcher's link is cut for 15 s (a :class:`~tcp_proxy.TcpProxy`
   between ``serve --connect`` and the router; the sim is on the router
   directly): trip reports sent during the cut never reach it. The shift is 1.25 h
   (the 15 min of sim time the cut costs, on top of the usual hour).

What must hold (issue 11): every task the fleet sent ends done (none failed), no
truck holds two tasks at once, the tonnes delivered are the trips times the
payload, and every truck works again after the fault (the issue saw 3 of 6
trucks parked for good after a cut: their trip reports were lost).
"""

from __future__ import annotations

import json
import signal
import sqlite3
import time
from contextlib import closing
from pathlib import Path
from typing import Any

from cli_child import CliProcess
from shift_checks import StatusLog, assert_shift_complete, wait_text
from tcp_proxy import TcpProxy
from zenoh_router_child import RouterChild

from dispatcher.protocol import Keys
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

START_S = 60.0
SHIFT_WALL_S = 300.0  # 1 h of sim time at 60x is 60 s; generous for a busy machine
DONE_BEFORE = 12  # tasks done before the fault
CUT_S = 15.0  # the fault itself: how long the dispatcher's link is down
SPEEDUP = 60
# trucks that dump during the cut wait for their ``done`` until it ends: 15 s of wall time
# is 15 min of sim time lost, so that shift is as much longer (>= 3 trips stays as strict)
CUT_SHIFT_H = 1.0 + CUT_S * SPEEDUP / 3600
KEYS = Keys("mine", "demo")


def _sim(endpoint: str, tmp_path: Path, hours: float = 1.0) -> CliProcess:
    return CliProcess(["sim", "--connect", endpoint, "--hours", f"{hours:g}",
                       "--speedup", str(SPEEDUP),
                       "--no-progress", "-v", "--out", str(tmp_path / "out")],
                      tmp_path / "sim.stderr")


def _serve(endpoint: str, tmp_path: Path) -> CliProcess:
    sp = CliProcess(["serve", "--connect", endpoint, "-v"], tmp_path / "serve.stderr",
                    data_dir=tmp_path / "data")
    assert sp.wait_line("serving", START_S) is not None, sp.stderr()
    return sp


def _finish(sim: CliProcess, serve: CliProcess, tmp_path: Path) -> dict[str, Any]:
    """Wait for the shift's end; stop ``serve`` (exit 0); the sim's report."""
    assert sim.proc.wait(timeout=SHIFT_WALL_S) == 0, sim.stderr()
    code = serve.stop()
    assert code == 0, serve.stderr()
    report: dict[str, Any] = json.loads((tmp_path / "out" / "report.json").read_text())
    return report


def _assert_shift_complete(report: dict[str, Any], log: StatusLog, tmp_path: Path, *,
                           min_trips: int = 3) -> None:
    """:func:`assert_shift_complete`; on failure, with the tasks the store has open at the end
    (a truck parked for good waits on one of them)."""
    try:
        assert_shift_complete(report, log, min_trips=min_trips)
    except AssertionError as exc:
        with closing(sqlite3.connect(tmp_path / "data" / "pitdispatch.sqlite3")) as db:
            rows = db.execute("SELECT task_id, status FROM tasks WHERE status IS NULL OR "
                              "status NOT IN ('done', 'failed') ORDER BY seq").fetchall()
        raise AssertionError(f"{exc}\nopen tasks in the store at the end: {rows}") from None


def test_kill_9_of_the_router_mid_shift_then_a_new_router_on_the_same_port(
        tmp_path: Path, free_port: Any) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    routers = [RouterChild(endpoint, tmp_path / "router-1.stderr").start(START_S)]
    serve = sim = None
    watcher: ZenohBus | None = None
    log = StatusLog()
    try:
        serve = _serve(endpoint, tmp_path)
        watcher = ZenohBus(client_config([endpoint], connect_timeout_s=START_S))
        watcher.subscribe(KEYS.task_status_all(), log.on_status)
        sim = _sim(endpoint, tmp_path)
        assert log.wait(lambda: len(log.done_by) >= DONE_BEFORE, SHIFT_WALL_S), sim.stderr()
        seen = len(serve.stderr_path.read_text(errors="replace"))
        assert routers[0].kill() == -signal.SIGKILL
        # the dispatcher's session has seen the loss: every truck's token went with it
        assert wait_text(serve.stderr_path, "offline", START_S, after=seen), serve.stderr()
        assert sim.proc.poll() is None, sim.stderr()
        routers.append(RouterChild(endpoint, tmp_path / "router-2.stderr").start(START_S))
        report = _finish(sim, serve, tmp_path)
    finally:
        if watcher is not None:
            watcher.close()
        for child in (sim, serve):
            if child is not None and child.proc.poll() is None:
                child.stop(sig=signal.SIGKILL)
        for router in routers:
            router.stop()
    _assert_shift_complete(report, log, tmp_path)


def test_a_15_s_cut_of_the_dispatchers_link_only_mid_shift(
        tmp_path: Path, zenoh_router: str) -> None:
    router_port = int(zenoh_router.rsplit(":", 1)[1])
    log = StatusLog()
    trips_at: list[float] = []  # monotonic arrival time of each TripReport (sim -> router)
    watcher = ZenohBus(client_config([zenoh_router], connect_timeout_s=START_S))
    sim = serve = None
    with TcpProxy(router_port) as proxy:
        try:
            watcher.subscribe(KEYS.task_status_all(), log.on_status)
            watcher.subscribe(KEYS.truck_trips_all(),
                              lambda _k, _p: trips_at.append(time.monotonic()))
            serve = _serve(proxy.endpoint, tmp_path)
            sim = _sim(zenoh_router, tmp_path, hours=CUT_SHIFT_H)
            assert log.wait(lambda: len(log.done_by) >= DONE_BEFORE, SHIFT_WALL_S), sim.stderr()
            seen = len(serve.stderr_path.read_text(errors="replace"))
            cut_at = time.monotonic()
            assert proxy.cut() >= 1
            # the dispatcher's session has seen the loss (every truck's token went with it)
            assert wait_text(serve.stderr_path, "offline", START_S, after=seen), serve.stderr()
            time.sleep(max(0.0, cut_at + CUT_S - time.monotonic()))  # the fault itself
            restored_at = time.monotonic()
            proxy.restore()
            assert sim.proc.poll() is None, sim.stderr()
            during = sum(cut_at <= t < restored_at for t in trips_at)
            assert during >= 1, "no trip report was sent during the cut: the fault tested nothing"
            report = _finish(sim, serve, tmp_path)
        finally:
            watcher.close()
            for child in (sim, serve):
                if child is not None and child.proc.poll() is None:
                    child.stop(sig=signal.SIGKILL)
    assert proxy.refused >= 1  # the dispatcher tried to reconnect while cut
    # every truck works again after the cut (none parked for good); one that needed a new
    # task during it waited the cut out (15 s at 60x: 900 s of sim time), so 2 trips may be
    # all it had time for in the shift
    with log.cond:
        after = {truck for t, truck in log.done_at if t > restored_at}
    assert after == {f"truck-{i}" for i in range(1, 13)}, sorted(after)
    _assert_shift_complete(report, log, tmp_path, min_trips=2)
