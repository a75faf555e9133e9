"""Waiting on a bus in tests (a module with a unique name on ``sys.path``, like cli_child)."""

from __future__ import annotations

import threading

import pytest

from dispatcher.transport import Bus

__all__ = ["settle"]


def settle(pub: Bus, sub: Bus | None = None, probe: str = "probe/settle") -> None:
    """Return once what ``sub`` (default ``pub`` itself) declared so far is routed for ``pub``.

    ``pub`` puts on ``probe`` until ``sub``'s subscriber on it sees one: 100 tries,
    50 ms each, then the test fails.
    """
    got = threading.Event()
    handle = (sub or pub).subscribe(probe, lambda _k, _p: got.set())
    try:
        for _ in range(100):
            pub.put(probe, b"{}")
            if got.wait(0.05):
                return
        pytest.fail(f"a probe put on {probe} did not arrive in {100 * 0.05:g} s")
    finally:
        handle.close()
