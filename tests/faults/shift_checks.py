"""What every fault test of a shift checks, and the waits they share.

- :class:`StatusLog`: every TaskStatus seen on the bus, in arrival order; which task
  each truck holds, and any truck given a task while another is open;
- :func:`assert_shift_complete`: the sim's report of a shift that went on through a
  fault (issue 11): no failed task, tonnes = trips x payload, every truck worked
  (>= 3 trips) and none fell behind the busiest by more than 3;
- :func:`wait_text`: a child's stderr file, read until it has a text (bounded).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dispatcher.protocol import TaskStatus, decode

__all__ = ["PAYLOAD_T", "StatusLog", "assert_shift_complete", "wait_text"]

PAYLOAD_T = 220.0
FLEET = 12
_POLL_S = 0.1


class StatusLog:
    """Every TaskStatus in arrival order; checks that no truck holds two open tasks."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.done_by: dict[str, str] = {}  # task -> the dispatcher that said done
        self.holding: dict[str, str] = {}  # truck -> its open task
        self.overlaps: list[str] = []
        self.done_at: list[tuple[float, str]] = []  # (time.monotonic(), truck) of each done

    def on_status(self, key: str, payload: bytes) -> None:
        s = decode(TaskStatus, payload)
        with self.cond:
            if s.truck_id is not None and s.status in ("assigned", "in_progress"):
                held = self.holding.get(s.truck_id)
                if held not in (None, s.task_id):
                    self.overlaps.append(f"{s.truck_id}: {s.task_id} while {held} is open")
                self.holding[s.truck_id] = s.task_id
            elif s.status in ("done", "failed"):
                if s.truck_id is not None and self.holding.get(s.truck_id) == s.task_id:
                    del self.holding[s.truck_id]
                if s.status == "done":
                    self.done_by[s.task_id] = s.header.sender
                    if s.truck_id is not None:
                        self.done_at.append((time.monotonic(), s.truck_id))
            self.cond.notify_all()

    def wait(self, cond: Callable[[], bool], timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(cond, timeout)


def assert_shift_complete(report: dict[str, Any], log: StatusLog, *,
                          min_trips: int = 3) -> None:
    """The shift went on through the fault: see the module docstring."""
    with log.cond:
        assert log.overlaps == [], log.overlaps
    fleet = report["fleet"]
    assert fleet["failed_tasks"] == 0, fleet
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * PAYLOAD_T), fleet
    trips = {t: r["trips"] for t, r in report["trucks"].items()}
    assert len(trips) == FLEET and min(trips.values()) >= min_trips, trips
    assert max(trips.values()) - min(trips.values()) <= 3, trips


def wait_text(path: Path, text: str, timeout: float, *, after: int = 0) -> bool:
    """Whether ``path`` has ``text`` past its first ``after`` characters within ``timeout``.

    A child writes its log there; the file is read again every 0.1 s (a bounded wait
    on the condition, not a sleep standing in for one).
    """
    deadline = time.monotonic() + timeout
    while True:
        if text in path.read_text(errors="replace")[after:]:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(_POLL_S)
