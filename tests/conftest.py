"""Shared fixtures: loopback ports and a Python Zenoh router (zenohd is not installable).

- ``free_port()``: a TCP port on 127.0.0.1 that was free a moment ago;
- ``zenoh_router``: the endpoint (``tcp/127.0.0.1:<port>``) of a router-mode
  :class:`~dispatcher.transport.zenoh_bus.ZenohBus` listening only there, closed after
  the test;
- ``zenoh_client()``: a client-mode ZenohBus connected to ``zenoh_router``,
  closed after the test;
- ``cli_process(args, stderr_path)``: a ``pitdispatch ARGS`` child process
  (``cli_child.CliProcess``) whose stdout lines can be waited for; killed after
  the test if still running;
- ``pg_cluster``: a throwaway PostgreSQL cluster (``pg_cluster.PgCluster``) for
  the session (one per xdist worker), stopped and deleted at the end; tests
  that use it are marked ``postgres``.

Every config lists its endpoints explicitly and has multicast scouting off.
Zenoh is imported inside the fixtures, so tests that do not use them never
load it.
"""

from __future__ import annotations

import signal
import socket
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from cli_child import CliProcess
from pg_cluster import PgCluster, find_bindir, missing_reason

if TYPE_CHECKING:
    from dispatcher.transport.zenoh_bus import ZenohBus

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
    from dispatcher.transport.zenoh_bus import ZenohBus, router_config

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
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config

    buses: list[ZenohBus] = []

    def make() -> ZenohBus:
        bus = ZenohBus(client_config([zenoh_router]))
        buses.append(bus)
        return bus

    yield make
    for bus in reversed(buses):
        bus.close()



# -- command-line children -----------------------------------------------------------------
@pytest.fixture
def cli_process() -> Iterator[Callable[[Sequence[str], Path], CliProcess]]:
    """A factory of :class:`CliProcess` children; any still running is killed after the test."""
    started: list[CliProcess] = []

    def start(args: Sequence[str], stderr_path: Path) -> CliProcess:
        child = CliProcess(args, stderr_path)
        started.append(child)
        return child

    yield start
    for child in started:
        if child.proc.poll() is None:
            child.stop(timeout=5.0, sig=signal.SIGKILL)

# -- browser tests (tests/dashboard): run them, or say in one line why not -----------------
def _browser_required() -> bool:
    import os

    return os.environ.get("CI") == "true" or os.environ.get("REQUIRE_BROWSER") == "1"


def _no_browser_reason() -> str | None:
    """Why browser tests cannot run here (no Chromium or no playwright), or None."""
    import importlib.util
    import os
    import shutil

    exe = os.environ.get("CHROMIUM_PATH") or shutil.which("chromium")
    if not exe or not os.access(exe, os.X_OK):
        return "no Chromium found"
    if importlib.util.find_spec("playwright") is None:
        return "the playwright package is missing"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Deselect ``browser`` (``postgres``) tests without a browser (PostgreSQL), unless required.

    With CI=true or REQUIRE_BROWSER=1 (REQUIRE_POSTGRES=1) nothing is deselected: a
    missing or broken browser (server) then fails those tests. An installed browser
    (server) that fails is always a failure, never a skip.
    """
    for marker, required, reason in (("browser", _browser_required, _no_browser_reason),
                                     ("postgres", _postgres_required, missing_reason)):
        if required() or reason() is None:
            continue
        deselected = [i for i in items if i.get_closest_marker(marker) is not None]
        if deselected:
            items[:] = [i for i in items if i.get_closest_marker(marker) is None]
            config.hook.pytest_deselected(items=deselected)


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    reason = None if _browser_required() else _no_browser_reason()
    if reason is not None:
        terminalreporter.write_line(
            f"BROWSER TESTS DID NOT RUN ({reason}): install Debian's chromium "
            "(apt-get install -y --no-install-recommends chromium) and pip install -e '.[dev]', "
            "or set CHROMIUM_PATH; CI=true or REQUIRE_BROWSER=1 makes a missing browser an error.",
            yellow=True, bold=True)
    reason = None if _postgres_required() else missing_reason()
    if reason is not None:
        terminalreporter.write_line(
            f"POSTGRESQL TESTS DID NOT RUN ({reason}): install Debian's postgresql "
            "(apt-get install -y --no-install-recommends postgresql) or set PG_BINDIR to the "
            "directory of initdb, pg_ctl and postgres; CI=true or REQUIRE_POSTGRES=1 makes a "
            "missing PostgreSQL an error.", yellow=True, bold=True)


# -- PostgreSQL tests (the store's backends): a throwaway cluster, or one line why not --------
def _postgres_required() -> bool:
    import os

    return os.environ.get("CI") == "true" or os.environ.get("REQUIRE_POSTGRES") == "1"


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[PgCluster]:
    """A PostgreSQL cluster on 127.0.0.1 for the session; ``create_database()`` per test.

    Only ``postgres`` tests reach it without PostgreSQL (when it is required): they fail
    here, with the reason.
    """
    reason = missing_reason()
    bindir = find_bindir()
    if reason is not None or bindir is None:
        pytest.fail(f"PostgreSQL is required (CI=true or REQUIRE_POSTGRES=1) but {reason}",
                    pytrace=False)
    cluster = PgCluster(bindir)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()
