"""When a task's truck has gone quiet or stopped getting anywhere: pure decisions.

Two rules, looked at once a second (:meth:`~dispatcher.service.tasks.TaskBook.on_tick`):

- **silence**: the truck's liveliness token has been gone ``silence_s``;
- **no progress**: the truck is online and says it is on the task's way
  (``idle`` with the task assigned, ``to_origin``, ``hauling``) but has neither
  moved :data:`MOVED_M` nor changed status for ``progress_s``. Queueing,
  loading and dumping are progress of their own (a queue at a shovel may be
  long), so they never trip it.

The first time a task trips the progress rule its current leg is planned again
from where the truck is (a new revision: a truck that lost its route gets one);
the second time it is taken off the truck. Taken off: an unnamed task goes back
to the queue for another truck, a named one fails (``unavailable`` for
silence, ``timeout`` for no progress), the reason naming the truck.

Times are ``time.monotonic()`` seconds of the dispatcher (wall time: a
simulated fleet in virtual time reports far faster than any deadline).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dispatcher.protocol import TruckState

__all__ = ["MOVED_M", "Progress", "Verdict", "moved", "verdict"]

MOVED_M = 5.0
"""A truck that moved less than this has not moved (GPS noise, creeping in a queue)."""
_ON_THE_WAY = ("idle", "to_origin", "hauling")


@dataclass(eq=False)
class Progress:
    """The last time a task's truck got somewhere: where, in which status, and strikes."""

    at: float
    x: float | None = None
    y: float | None = None
    status: str | None = None
    replanned: bool = False

    def seen(self, state: TruckState, now: float) -> None:
        """Note a state report of the task's truck: progress if it moved or changed status."""
        if self.x is None or self.y is None or self.status is None \
                or moved((self.x, self.y, self.status), state) or state.status not in _ON_THE_WAY:
            self.at, self.x, self.y, self.status = now, state.x, state.y, state.status


def moved(since: tuple[float, float, str], state: TruckState) -> bool:
    """Whether a truck left ``since`` (x, y, status): moved :data:`MOVED_M` or changed status."""
    x, y, status = since
    return math.hypot(state.x - x, state.y - y) >= MOVED_M or state.status != status


Verdict = Literal["ok", "replan", "off_silent", "off_stuck"]


def verdict(progress: Progress, *, offline_since: float | None, now: float, silence_s: float,
            progress_s: float) -> Verdict:
    """What to do about one live task now (see the module).

    >>> p = Progress(at=0.0, x=0.0, y=0.0, status="hauling")
    >>> verdict(p, offline_since=None, now=10.0, silence_s=30, progress_s=60)
    'ok'
    >>> verdict(p, offline_since=None, now=61.0, silence_s=30, progress_s=60)
    'replan'
    >>> p.replanned = True
    >>> verdict(p, offline_since=None, now=61.0, silence_s=30, progress_s=60)
    'off_stuck'
    >>> verdict(p, offline_since=5.0, now=40.0, silence_s=30, progress_s=60)
    'off_silent'
    """
    if offline_since is not None:
        return "off_silent" if now - offline_since >= silence_s else "ok"
    if progress.status not in _ON_THE_WAY or now - progress.at < progress_s:
        return "ok"
    return "off_stuck" if progress.replanned else "replan"
