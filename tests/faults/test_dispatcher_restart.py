"""Faults with real processes: ``pitdispatch serve`` killed with SIGKILL mid-shift and
restarted on its store, a ``pitdispatch sim`` fleet driving over Zenoh throughout.

What must hold (issue 11): every task the fleet sent ends done or failed, the tonnes
delivered are the trips times the payload, and every truck works again after the
restart (none is parked for good).
"""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path
from typing import Any

import pytest
from cli_child import CliProcess

from dispatcher.protocol import Keys, TaskStatus, decode
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

START_S = 60.0
SHIFT_WALL_S = 300.0  # 1 h of sim time at 60x is 60 s; generous for a busy machine
KEYS = Keys("mine", "demo")


def test_kill_9_of_the_only_dispatcher_mid_shift_then_a_restart(
        tmp_path: Path, free_port: Any) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = tmp_path / "data"

    def serve(name: str) -> CliProcess:
        sp = CliProcess(["serve", "--listen", endpoint, "-v"], tmp_path / f"{name}.stderr",
                        data_dir=data)
        assert sp.wait_line("serving", START_S) is not None, sp.stderr()
        return sp

    first = serve("serve-1")
    watcher = ZenohBus(client_config([endpoint], connect_timeout_s=START_S))
    done_before: dict[str, int] = {}
    cond = threading.Condition()

    def on_status(key: str, payload: bytes) -> None:
        status = decode(TaskStatus, payload)
        if status.status == "done" and status.truck_id is not None:
            with cond:
                done_before[status.task_id] = 1
                cond.notify_all()

    sim = None
    second = None
    try:
        watcher.subscribe(KEYS.task_status_all(), on_status)
        sim = CliProcess(["sim", "--connect", endpoint, "--hours", "1", "--speedup", "60",
                          "--no-progress", "-v", "--out", str(tmp_path / "out")],
                         tmp_path / "sim.stderr")
        with cond:  # some work done before the kill: 12 tasks finished
            assert cond.wait_for(lambda: len(done_before) >= 12, SHIFT_WALL_S), sim.stderr()
        first.proc.kill()
        assert first.stop(timeout=START_S) == -signal.SIGKILL
        second = serve("serve-2")
        assert sim.proc.wait(timeout=SHIFT_WALL_S) == 0, sim.stderr()
        report = json.loads((tmp_path / "out" / "report.json").read_text())
    finally:
        watcher.close()
        if sim is not None and sim.proc.poll() is None:
            sim.stop(sig=signal.SIGKILL)
        if second is not None:
            assert second.stop() == 0, second.stderr()
    fleet = report["fleet"]
    assert fleet["failed_tasks"] == 0
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * 220.0)
    # every truck worked after the restart: more trips than the 12 tasks done before it
    # could give it (1-2 each), at most two tasks short of the busiest truck's count
    trips = {t: r["trips"] for t, r in report["trucks"].items()}
    assert len(trips) == 12 and min(trips.values()) >= 3, trips
    assert max(trips.values()) - min(trips.values()) <= 3, trips
