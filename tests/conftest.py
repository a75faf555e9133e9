"""Shared fixtures: loopback ports and a Python Zenoh router (zenohd is not installable).

- ``free_port()``: a TCP port on 127.0.0.1 that was free a moment ago;
- ``zenoh_router``: the endpoint (``tcp/127.0.0.1:<port>``) of a router-mode
  :class:`~dispatcher.zenoh_bus.ZenohBus` listening only there, closed after
  the test;
- ``zenoh_client()``: a client-mode ZenohBus connected to ``zenoh_router``,
  closed after the test.

Every config lists its endpoints explicitly and has multicast scouting off.
Zenoh is imported inside the fixtures, so tests that do not use them never
load it.
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from dispatcher.zenoh_bus import ZenohBus

_ROUTER_ATTEMPTS = 5  # another process may take the picked port before the router listens


def _pick_free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Call it for each port needed: binds 127.0.0.1:0, reads the port, closes."""
    return _pick_free_port


@pytest.fixture
def zenoh_router() -> Iterator[str]:
    """A Python Zenoh router on loopback; yields its endpoint."""
    from dispatcher.zenoh_bus import ZenohBus, router_config

    error: Exception | None = None
    for _ in range(_ROUTER_ATTEMPTS):
        endpoint = f"tcp/127.0.0.1:{_pick_free_port()}"
        try:
            router = ZenohBus(router_config([endpoint]))
        except ConnectionError as exc:
            error = exc
            continue
        try:
            yield endpoint
        finally:
            router.close()
        return
    raise RuntimeError(f"no Zenoh router after {_ROUTER_ATTEMPTS} ports") from error


@pytest.fixture
def zenoh_client(zenoh_router: str) -> Iterator[Callable[[], ZenohBus]]:
    """A factory of client buses connected to ``zenoh_router``; all closed after the test."""
    from dispatcher.zenoh_bus import ZenohBus, client_config

    buses: list[ZenohBus] = []

    def make() -> ZenohBus:
        bus = ZenohBus(client_config([zenoh_router]))
        buses.append(bus)
        return bus

    yield make
    for bus in reversed(buses):
        bus.close()
