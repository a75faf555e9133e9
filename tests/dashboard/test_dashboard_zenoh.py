"""``pitdispatch dashboard --connect`` as a process, beside a real ``pitdispatch serve``."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from dash_helpers import header

from dispatcher.protocol import Keys, TruckState, encode
from dispatcher.transport.zenoh_bus import ZenohBus, client_config

KEYS = Keys("mine", "demo")
START_S = 60.0  # a child process's start, bounded
WAIT_S = 30.0  # a reconnect takes up to ~4 s with zenoh's default retry (ZENOH.md)


def _poll_state(url: str, pred: Callable[[dict[str, Any]], bool], timeout_s: float,
                what: str) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = httpx.get(url + "api/state", timeout=5).json()
        if pred(body):
            return body
        time.sleep(0.1)  # polling an HTTP endpoint: there is no event to wait on
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last state: {body}")


def test_cli_dashboard_follows_a_served_dispatcher_through_a_restart(
        tmp_path: Path, free_port: Callable[[], int], cli_process: Callable[..., Any]) -> None:
    """A real ``serve`` (its embedded router included) stops and starts again on its port:
    the dashboard's session reconnects by itself and the page shows the outage as a gap."""
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    url = f"http://127.0.0.1:{port}/"
    serve_args = ["serve", "--listen", endpoint, "--workers", "0", "--site", "demo"]
    serve = cli_process(serve_args, tmp_path / "serve-1.stderr")
    assert serve.wait_line("serving", START_S), (serve.lines, serve.stderr())
    dash = cli_process(["dashboard", "--connect", endpoint, "--port", str(port),
                        "--site", "demo"], tmp_path / "dash.stderr")
    assert dash.wait_line(f"dashboard at {url}", START_S), (dash.lines, dash.stderr())

    body = _poll_state(url, lambda b: b["online"] and b["metrics"] is not None, WAIT_S,
                       "the dispatcher's metrics")
    assert [d["dispatcher_id"] for d in body["dispatchers"]] == ["dispatcher-1"]
    with ZenohBus(client_config([endpoint])) as truck:  # a truck reports over the router
        state = TruckState(header=header("truck-3"), truck_id="truck-3", x=100.0, y=200.0,
                           status="hauling", loaded=True, payload_t=220.0)
        truck.put(KEYS.truck_state("truck-3"), encode(state))
        body = _poll_state(url, lambda b: any(t["truck_id"] == "truck-3" and t["x"] == 100.0
                                              for t in b["trucks"]), WAIT_S, "truck-3's state")

    assert serve.stop(sig=signal.SIGTERM) == 0, serve.stderr()
    gone = _poll_state(url, lambda b: not b["online"], WAIT_S, "the dispatcher to go")
    assert gone["offline_since"] is not None

    again = cli_process(serve_args, tmp_path / "serve-2.stderr")
    assert again.wait_line("serving", START_S), (again.lines, again.stderr())
    # its token may come back before its first metrics message: wait for that message
    back = _poll_state(url, lambda b: b["online"] and b["dispatchers"]
                       and b["dispatchers"][0]["restarts"] == 1, WAIT_S,
                       "the dispatcher to come back (its first metrics)")
    assert back["metrics"] is not None
    assert len(back["gaps"]) == 1 and back["gaps"][0][0] < back["gaps"][0][1], back["gaps"]

    assert dash.stop(sig=signal.SIGINT) == 0, dash.stderr()
    assert dash.wait_line("stopped", 5.0) is not None, dash.lines
    assert again.stop(sig=signal.SIGTERM) == 0, again.stderr()


def test_cli_dashboard_unreachable_router_is_one_line(free_port: Any) -> None:
    port = free_port()
    proc = subprocess.run(
        [sys.executable, "-m", "dispatcher.cli", "dashboard", "--connect",
         f"tcp/127.0.0.1:{free_port()}", "--port", str(port), "--connect-timeout", "0"],
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.startswith("pitdispatch: error [unavailable]: cannot reach the Zenoh")
