"""Helpers of the recording tests (a module with a unique name, like dash_helpers)."""

from __future__ import annotations

import gzip
import json
import threading
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dispatcher.protocol import Header, Keys, TruckState, encode
from dispatcher.recording import FORMAT, VERSION, Recorder, RecordSummary
from dispatcher.transport import Bus, InMemoryBus

KEYS = Keys("mine", "demo")
WAIT_S = 60.0  # the longest any event is waited for (shared machines are slow)
SENTINEL = "test/sentinel"  # outside the site's root: never recorded


def gz(data: bytes) -> bytes:
    """``data`` gzipped, the same bytes every time (mtime 0: stable test ids under xdist)."""
    return gzip.compress(data, mtime=0)


def header_line(**changes: Any) -> dict[str, Any]:
    """A recording's header object as the file format documents it."""
    obj: dict[str, Any] = {"format": FORMAT, "version": VERSION, "site": KEYS.site,
                           "prefix": KEYS.prefix, "key_root": KEYS.root,
                           "started_utc": "2026-12-24T06:00:00.000000+00:00"}
    obj.update(changes)
    return obj


def write_recording(path: Path, lines: Iterable[dict[str, Any] | bytes], *,
                    header: dict[str, Any] | None = None, trailer: bool = True) -> Path:
    """Write a recording by hand (the documented format): header, ``lines``, a trailer.

    A ``bytes`` item is written as it is (for garbage lines).
    """
    body = [header or header_line(), *lines]
    if trailer:
        body.append({"end": True, "messages": 0, "alive": 0, "dropped": 0, "after_stop": 0,
                     "bytes": 0, "duration_s": 0.0, "stopped": "signal"})
    with gzip.open(path, "wb") as f:
        for item in body:
            f.write(item if isinstance(item, bytes) else
                    json.dumps(item, separators=(",", ":")).encode() + b"\n")
    return path


def truck_state(truck_id: str, x: float, y: float, seq: int = 1) -> bytes:
    return encode(TruckState(header=Header(sender=truck_id, seq=seq, stamp=datetime.now(UTC)),
                             truck_id=truck_id, x=x, y=y, status="hauling", loaded=True,
                             payload_t=200.0))


class Collector:
    """Collects ``(key, payload)`` puts and ``(key, alive)`` changes; waits for counts."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.alive: list[tuple[str, bool]] = []
        self._cond = threading.Condition()

    def on_put(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.puts.append((key, payload))
            self._cond.notify_all()

    def on_alive(self, key: str, alive: bool) -> None:
        with self._cond:
            self.alive.append((key, alive))
            self._cond.notify_all()

    def attach(self, bus: Bus, key_root: str = KEYS.root) -> None:
        bus.subscribe(f"{key_root}/**", self.on_put)
        bus.watch_alive(f"{key_root}/alive/**", self.on_alive)

    def wait_puts(self, n: int, timeout: float = WAIT_S) -> list[tuple[str, bytes]]:
        with self._cond:
            self._cond.wait_for(lambda: len(self.puts) >= n, timeout)
            return list(self.puts)

    def wait_alive(self, n: int, timeout: float = WAIT_S) -> list[tuple[str, bool]]:
        with self._cond:
            self._cond.wait_for(lambda: len(self.alive) >= n, timeout)
            return list(self.alive)


def delivered(pub: Bus, rec_bus: Bus) -> None:
    """Return once every put ``pub`` made so far has reached ``rec_bus``'s handlers.

    A sentinel subscriber on ``rec_bus`` (one delivery thread per in-memory
    session) is called after the handlers of everything put before it.
    """
    got = threading.Event()
    handle = rec_bus.subscribe(SENTINEL, lambda _k, _p: got.set())
    try:
        pub.put(SENTINEL, b"")
        assert got.wait(WAIT_S), "the sentinel did not arrive"
    finally:
        handle.close()


def record_messages(out: Any, puts: Sequence[tuple[str, bytes]], *,
                    tokens: Sequence[str] = (), withdraw: Sequence[str] = (),
                    **kwargs: Any) -> RecordSummary:
    """Record ``puts`` on an in-memory bus: ``tokens`` alive before it starts,
    ``withdraw`` (some of them) withdrawn after the puts."""
    bus = InMemoryBus()
    pub = bus.connect()
    try:
        held = {k: pub.token(k) for k in tokens}
        recorder = Recorder(out, KEYS, **kwargs)
        recorder.start(bus)
        for key, payload in puts:
            pub.put(key, payload)
        for k in withdraw:
            held.pop(k).close()
        delivered(pub, bus)
        return recorder.close()
    finally:
        pub.close()
        bus.close()
