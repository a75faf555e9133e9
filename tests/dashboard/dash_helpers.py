"""Helpers shared by the dashboard tests (a module with a unique name, not conftest)."""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import UTC, datetime

from dispatcher.protocol import Header, Keys, TruckState, encode
from dispatcher.site import Site
from dispatcher.transport import Bus, Closeable

SPEEDUP = 30.0
SIM_S = 360.0  # sim seconds: 12 s of wall time at SPEEDUP
TRUCKS = 6


class FakeClock:
    """A clock the test steps by hand (epoch seconds)."""

    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


_seq = iter(range(1, 10**9))


def header(sender: str = "test") -> Header:
    return Header(sender=sender, seq=next(_seq), stamp=datetime.now(UTC))


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``pred()`` (for conditions with no event to wait on), failing after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


class Fleet:
    """A test's trucks: a bus session that keeps their liveliness tokens and reports states."""

    def __init__(self, bus: Bus, keys: Keys, site: Site) -> None:
        self.bus = bus
        self.keys = keys
        self.site = site
        self._seq = 0
        self._tokens: list[Closeable] = []

    def online(self, truck_id: str, at: str) -> None:
        """``truck_id`` alive and idle at the named location ``at``."""
        self._tokens.append(self.bus.token(self.keys.alive_truck(truck_id)))
        x, y, z = self.site.terrain.world(*self.site.terrain.locations[at])
        self._seq += 1
        self.bus.put(self.keys.truck_state(truck_id), encode(TruckState(
            header=Header(sender=truck_id, seq=self._seq, stamp=datetime.now(UTC)),
            truck_id=truck_id, x=x, y=y, z=z, status="idle")))

    def close(self) -> None:
        for token in self._tokens:
            token.close()
