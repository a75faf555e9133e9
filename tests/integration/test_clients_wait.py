"""Clients that wait for their router, and a sim that reports when it is stopped (issue 11).

Real ``pitdispatch`` processes on loopback: every endpoint is 127.0.0.1 with an
explicit port, multicast scouting is off (``ZenohBus`` forces it). Every wait
is on a child's output (read by threads into a condition) or its exit, with a
deadline; nothing sleeps to synchronise.

- ``dashboard``, ``sim`` and ``serve --connect`` started before their router
  say once on stderr that they wait for it, then go on once it is up: the
  dashboard serves its page, the sim runs its shift, serve serves;
- still without a router after ``--connect-timeout 1``: exit 1 with
  ``error [unavailable]`` and no Rust source location (nor in the bus's
  ``ValueError`` s);
- SIGINT or SIGTERM while a client waits for its router: ``stopped``, exit 0;
- ``sim --embedded --speedup 50`` stopped by SIGTERM or SIGINT mid-shift:
  exit 0, no traceback, report.json with ``run.stopped`` and the sim time
  reached; stopped while it waits for a dispatcher: a report of 0 s.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
from cli_child import PITDISPATCH

from dispatcher.transport.zenoh_bus import ZenohBus, router_config

DEADLINE_S = 60.0  # any one wait: this machine is shared and slow
STOP_S = 20.0  # a signal to the child's exit; well below the default connect timeout (60 s)
SHIFT_S = 8 * 3600


def pick_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Child:
    """``pitdispatch ARGS`` with stdout and stderr read (in chunks) into text to wait on.

    The environment is the test's without ``PITDISPATCH_*`` variables, and with
    a data directory of its own (as ``cli_child.CliProcess``). The sim's progress
    bar rewrites its line with ``\\r``, so output is kept as text, not lines.
    """

    def __init__(self, args: Sequence[str], data_dir: Path) -> None:
        env = {k: v for k, v in os.environ.items() if not k.upper().startswith("PITDISPATCH_")}
        env["PITDISPATCH_DATA_DIR"] = str(data_dir)
        self.args = [str(PITDISPATCH), *args]
        self.text = {"stdout": "", "stderr": ""}
        self._cond = threading.Condition()
        self._open = 2
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, env=env)
        self._readers = [threading.Thread(target=self._read, args=(name, stream), daemon=True)
                         for name, stream in (("stdout", self.proc.stdout),
                                              ("stderr", self.proc.stderr))]
        for reader in self._readers:
            reader.start()

    def _read(self, name: str, stream: object) -> None:
        fd = stream.fileno()  # type: ignore[attr-defined]
        while chunk := os.read(fd, 65536):
            with self._cond:
                self.text[name] += chunk.decode(errors="replace")
                self._cond.notify_all()
        with self._cond:
            self._open -= 1
            self._cond.notify_all()

    def wait_for(self, stream: str, found: Callable[[str], bool],
                 timeout: float = DEADLINE_S) -> bool:
        """True once ``found(text so far)``; False at the end of the output or the timeout."""
        with self._cond:
            return self._cond.wait_for(
                lambda: found(self.text[stream]) or self._open == 0, timeout) and \
                found(self.text[stream])

    def wait_text(self, stream: str, text: str, timeout: float = DEADLINE_S) -> bool:
        return self.wait_for(stream, lambda t: text in t, timeout)

    def exit_code(self, timeout: float) -> int | None:
        """The exit status, once the output is read to its end; None if still running."""
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        for reader in self._readers:
            reader.join(timeout=5.0)
        return rc

    def stop(self, sig: int = signal.SIGTERM, timeout: float = STOP_S) -> int | None:
        """Send ``sig``, wait for the exit; SIGKILL (and None) if it takes longer."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        rc = self.exit_code(timeout)
        if rc is None:
            self.proc.kill()
            self.exit_code(timeout)
        return rc

    def __repr__(self) -> str:
        return (f"Child({' '.join(self.args[1:])}: rc {self.proc.poll()}, stdout "
                f"{self.text['stdout'][-2000:]!r}, stderr {self.text['stderr'][-3000:]!r})")


@pytest.fixture
def child(tmp_path: Path) -> Iterator[Callable[..., Child]]:
    """A factory of :class:`Child` processes; any still running is killed after the test."""
    started: list[Child] = []

    def start(*args: str) -> Child:
        c = Child(args, tmp_path / f"data-{len(started)}")
        started.append(c)
        return c

    yield start
    for c in started:
        if c.proc.poll() is None:
            c.stop(signal.SIGKILL, timeout=5.0)


def waiting_line(endpoint: str, timeout_s: float = 60) -> str:
    return f"waiting up to {timeout_s:g} s for a Zenoh router at {endpoint}; Ctrl-C to stop"


def assert_clean(c: Child) -> None:
    """No traceback and no Rust source location on the child's stderr."""
    assert "Traceback" not in c.text["stderr"], c
    assert ".rs:" not in c.text["stderr"], c


def serve_router(child: Callable[..., Child], endpoint: str) -> Child:
    """``pitdispatch serve --listen endpoint``, waited for until it serves."""
    sp = child("serve", "--listen", endpoint, "--workers", "0")
    assert sp.wait_text("stdout", "serving"), sp
    return sp


# -- 1. started before the router: wait once, then go on ---------------------------------
def test_a_dashboard_started_before_its_router_waits_then_serves_its_page(
        child: Callable[..., Child]) -> None:
    endpoint, http = f"tcp/127.0.0.1:{pick_port()}", pick_port()
    dash = child("dashboard", "--connect", endpoint, "--port", str(http))
    assert dash.wait_text("stderr", waiting_line(endpoint)), dash
    assert dash.proc.poll() is None and "dashboard at" not in dash.text["stdout"], dash

    sp = serve_router(child, endpoint)
    assert dash.wait_text("stdout", "dashboard at"), dash
    with urllib.request.urlopen(f"http://127.0.0.1:{http}/", timeout=10.0) as resp:
        assert resp.status == 200
        assert "<html" in resp.read().decode().lower()
    assert dash.stop() == 0, dash
    assert sp.stop() == 0, sp
    assert dash.text["stderr"].count("waiting") == 1, dash
    assert_clean(dash)


def test_a_sim_started_before_its_router_waits_then_runs_its_shift(
        child: Callable[..., Child], tmp_path: Path) -> None:
    endpoint, out = f"tcp/127.0.0.1:{pick_port()}", tmp_path / "out"
    sim = child("sim", "--connect", endpoint, "--hours", "0.05", "--no-progress",
                "--out", str(out))
    assert sim.wait_text("stderr", waiting_line(endpoint)), sim

    sp = serve_router(child, endpoint)
    try:
        assert sim.exit_code(DEADLINE_S) == 0, sim
    finally:
        assert sp.stop() == 0, sp
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["stopped"] is False and report["run"]["dispatcher"] == "dispatcher-1"
    assert report["duration_s"] == pytest.approx(0.05 * 3600)
    assert sim.text["stderr"].count("waiting") == 1, sim
    assert_clean(sim)


def test_serve_connect_started_before_its_router_waits_then_serves(
        child: Callable[..., Child]) -> None:
    endpoint = f"tcp/127.0.0.1:{pick_port()}"
    sp = child("serve", "--connect", endpoint, "--workers", "0")
    assert sp.wait_text("stderr", waiting_line(endpoint)), sp
    assert "serving" not in sp.text["stdout"], sp
    with ZenohBus(router_config([endpoint])):
        assert sp.wait_text("stdout", "serving"), sp
        assert sp.stop() == 0, sp
    assert sp.text["stderr"].count("waiting") == 1, sp
    assert_clean(sp)


# -- 2. still no router after --connect-timeout: unavailable, no source path ----------------
@pytest.mark.parametrize("command", [["dashboard", "--port", "0"], ["sim", "--no-progress"],
                                     ["serve", "--workers", "0"]],
                         ids=["dashboard", "sim", "serve"])
def test_a_client_without_a_router_after_its_timeout_exits_1_unavailable(
        child: Callable[..., Child], command: list[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{pick_port()}"
    c = child(*command, "--connect", endpoint, "--connect-timeout", "1")
    assert c.exit_code(DEADLINE_S) == 1, c
    lines = c.text["stderr"].splitlines()
    assert lines == [waiting_line(endpoint, 1), lines[-1]], c
    assert re.fullmatch(rf"pitdispatch: error \[unavailable\]: cannot reach the Zenoh router at "
                        rf"{re.escape(endpoint)}: none accepted the session within 1 s .+",
                        lines[-1]), c
    assert c.text["stdout"] == "", c
    assert_clean(c)


@pytest.mark.parametrize("call", [
    lambda bus: bus.subscribe("a//b", lambda key, payload: None),
    lambda bus: bus.put("a/**/", b"x"),
    lambda bus: bus.get("a//b", b""),
    lambda bus: bus.token("**/x/"),
    lambda bus: ZenohBus({"mode": "bogus"}),
], ids=["subscribe", "put", "get", "token", "config"])
def test_a_value_error_of_the_bus_has_zenohs_reason_without_its_source_location(
        call: Callable[[ZenohBus], object]) -> None:
    with ZenohBus(router_config([f"tcp/127.0.0.1:{pick_port()}"])) as bus, \
            pytest.raises(ValueError) as e:
        call(bus)
    assert ("Invalid Key Expr" in str(e.value) or "unknown variant" in str(e.value)), e.value
    assert ".rs:" not in str(e.value) and "/root/" not in str(e.value)


# -- 3. a signal while a client waits for its router ----------------------------------------
@pytest.mark.parametrize(("command", "sig"), [
    (["dashboard", "--port", "0"], signal.SIGINT),
    (["dashboard", "--port", "0"], signal.SIGTERM),
    (["serve", "--workers", "0"], signal.SIGTERM),
    (["sim", "--no-progress"], signal.SIGINT),
], ids=["dashboard-int", "dashboard-term", "serve-term", "sim-int"])
def test_a_signal_while_a_client_waits_for_its_router_stops_it_with_0(
        child: Callable[..., Child], command: list[str], sig: int) -> None:
    endpoint = f"tcp/127.0.0.1:{pick_port()}"
    c = child(*command, "--connect", endpoint)
    assert c.wait_text("stderr", waiting_line(endpoint)), c
    t0 = time.monotonic()
    assert c.stop(sig) == 0, c  # within STOP_S, a third of the 60 s it would wait
    assert time.monotonic() - t0 < STOP_S
    assert "stopped" in c.text["stdout"], c
    assert c.text["stderr"].strip() == waiting_line(endpoint), c


# -- 4. sim stopped by a signal: the report of the shift so far -------------------------------
def progressed(text: str) -> bool:
    """The progress bar shows some sim seconds done (``n/28800``, n > 0)."""
    return any(int(m[1]) > 0 for m in re.finditer(rf"(\d+)/{SHIFT_S}\b", text))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["term", "int"])
def test_sim_stopped_by_a_signal_mid_shift_writes_the_report_of_the_shift_so_far(
        child: Callable[..., Child], tmp_path: Path, sig: int) -> None:
    out = tmp_path / "out"
    sim = child("sim", "--embedded", "--hours", "8", "--speedup", "50", "--out", str(out))
    assert sim.wait_for("stderr", progressed), sim
    assert sim.stop(sig, timeout=DEADLINE_S) == 0, sim  # the plots are drawn before the exit
    assert_clean(sim)
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["stopped"] is True
    assert 0 < report["duration_s"] < SHIFT_S
    assert (out / "trips.csv").is_file() and (out / "tonnes.png").is_file()
    assert "stopped by a signal at sim time" in sim.text["stdout"], sim
    assert "tonnes" in sim.text["stdout"], sim  # the summary table


def test_sim_stopped_while_it_waits_for_a_dispatcher_writes_a_report_of_0_s(
        child: Callable[..., Child], tmp_path: Path, zenoh_router: str) -> None:
    out = tmp_path / "out"
    sim = child("sim", "--connect", zenoh_router, "--no-progress", "-v", "--out", str(out))
    assert sim.wait_text("stderr", "for a dispatcher on mine/demo"), sim
    assert sim.stop(signal.SIGTERM, timeout=DEADLINE_S) == 0, sim
    assert_clean(sim)
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["stopped"] is True and report["run"]["dispatcher"] is None
    assert report["duration_s"] == 0
    assert "stopped by a signal at sim time 0.00 h" in sim.text["stdout"], sim
