"""``pitdispatch record``, ``replay`` and ``dashboard --replay``: flags, errors, and for real.

In process through ``main(argv)`` with the client session replaced by an
in-memory one (no zenoh is mocked: the in-memory bus is the transport's own
twin); over real Zenoh on loopback (a Python router, the ``zenoh_router``
fixture) with ``record`` and ``replay`` as child processes; and the
dashboard's ``--replay`` as a child process read over HTTP. Waits are events
or bounded polls with generous deadlines; nothing sleeps to synchronise.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from bus_wait import settle
from rec_helpers import (
    KEYS,
    WAIT_S,
    Collector,
    gz,
    header_line,
    record_messages,
    truck_state,
    write_recording,
)

import dispatcher.cli.record
from dispatcher.cli import build_parser, main
from dispatcher.recording import RecordingError, open_recording
from dispatcher.transport import InMemoryBus

START_S = 60.0  # a child process's start, bounded


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_bad_request(rc: int, err: str, *says: str) -> None:
    assert rc == 1
    assert err.count("\n") == 1, f"one line on stderr, got {err!r}"
    assert err.startswith("pitdispatch: error [bad_request]: "), err
    assert "Traceback" not in err
    for text in says:
        assert text in err, err


@pytest.fixture
def net() -> Iterator[InMemoryBus]:
    """An in-memory network; ``client_bus`` of record and replay opens sessions on it."""
    bus = InMemoryBus()
    yield bus
    bus.close()


@pytest.fixture
def memory_client(net: InMemoryBus, monkeypatch: pytest.MonkeyPatch) -> InMemoryBus:
    monkeypatch.setattr(dispatcher.cli.record, "client_bus", lambda args: net.connect())
    return net


# -- flags ------------------------------------------------------------------------------------

def subparser(command: str) -> argparse.ArgumentParser:
    action = next(a for a in build_parser()._actions
                  if isinstance(a, argparse._SubParsersAction))
    return action.choices[command]


@pytest.mark.parametrize("command", ["record", "replay", "dashboard"])
def test_help_shows_the_default_of_every_option_that_takes_a_value(command: str) -> None:
    p = subparser(command)
    formatter = p._get_formatter()
    for action in p._actions:
        if action.nargs == 0 or not action.option_strings or action.required:
            continue
        text = " ".join(formatter._expand_help(action).split())
        assert "default" in text, (command, action.option_strings, text)
        if action.default is not None:
            shown = f"{action.default:g}" if isinstance(action.default, float) else \
                str(action.default)
            assert shown in text, (command, action.option_strings, text)


@pytest.mark.parametrize("argv", [
    ["replay", "f.gz", "--speed", "-1"],
    ["replay", "f.gz", "--speed", "fast"],
    ["record", "--out", "f.gz", "--max-mb", "0"],
    ["record", "--out", "f.gz", "--duration", "0"],
    ["record"],  # --out is required
    ["dashboard", "--replay", "f.gz", "--connect", "tcp/127.0.0.1:7447"],  # one or the other
])
def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "usage:" in capsys.readouterr().err


# -- replay: a bad file is one bad_request line, before any connection --------------------------

BAD_FILES: list[tuple[bytes, str]] = [
    (b"", "it is empty"),
    (b"just text\n", "not a gzip file"),
    (gz(b"\x00\x01 garbage\n"), "not a JSON line"),
    (gz(json.dumps(header_line(version=7)).encode() + b"\n"), "version 7"),
    (gz(json.dumps(header_line(format="pcap")).encode() + b"\n"),
     "not a pitdispatch recording"),
    (gz(json.dumps(header_line()).encode()[:40]), "before its header line"),
]


@pytest.mark.parametrize(("content", "says"), BAD_FILES)
@pytest.mark.parametrize("command", [["replay"], ["dashboard", "--replay"]])
def test_a_bad_file_is_one_bad_request_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch, command: list[str],
                                            content: bytes, says: str) -> None:
    def no_connection(args: Any) -> Any:
        raise AssertionError("a bad file must fail before connecting")

    monkeypatch.setattr(dispatcher.cli.record, "client_bus", no_connection)
    path = tmp_path / "bad.jsonl.gz"
    path.write_bytes(content)
    port = ["--port", "0"] if command[0] == "dashboard" else []
    rc, out, err = run(capsys, *command, str(path), *port)
    assert_bad_request(rc, err, says)
    assert out == ""


def test_a_missing_file_is_a_bad_request(capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path) -> None:
    rc, _, err = run(capsys, "replay", str(tmp_path / "none.gz"))
    assert_bad_request(rc, err, "cannot read", "none.gz")


def test_replay_publishes_every_message_and_prints_one_summary(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, memory_client: InMemoryBus) -> None:
    puts = [(KEYS.truck_state(f"t{i}"), truck_state(f"t{i}", i, i)) for i in range(20)]
    puts.append((f"{KEYS.root}/raw", bytes(range(256))))
    path = tmp_path / "r.jsonl.gz"
    record_messages(path, puts)
    got = Collector()
    sub = memory_client.connect()
    got.attach(sub)
    rc, out, err = run(capsys, "replay", str(path), "--speed", "0")
    assert rc == 0, err
    assert got.wait_puts(len(puts)) == puts
    lines = out.splitlines()
    assert lines[0].startswith(f"replaying {path} (mine/demo, recorded ")
    assert lines[-1].startswith(f"replayed {len(puts)} messages, 0 liveliness changes")
    assert "truncated" not in out and len(lines) == 2
    sub.close()


def test_replay_of_a_cut_file_says_it_was_truncated(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, memory_client: InMemoryBus) -> None:
    path = tmp_path / "r.jsonl.gz"
    rng = random.Random(3)
    record_messages(path, [(f"{KEYS.root}/n/{i}", rng.randbytes(500)) for i in range(100)],
                    flush_s=0.0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    rc, out, err = run(capsys, "replay", str(path), "--speed", "0")
    assert rc == 0, err
    assert "; the file was truncated after line " in out.splitlines()[-1]


def test_a_garbage_line_midway_fails_after_what_came_before(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, memory_client: InMemoryBus) -> None:
    path = write_recording(tmp_path / "g.gz", [
        {"t": 0.0, "key": f"{KEYS.root}/a", "payload": "first"}, b"\xde\xad garbage\n",
        {"t": 0.1, "key": f"{KEYS.root}/b", "payload": "never"}])
    got = Collector()
    sub = memory_client.connect()
    got.attach(sub)
    rc, _, err = run(capsys, "replay", str(path), "--speed", "0")
    assert_bad_request(rc, err, "line 3: not a JSON line")
    assert got.wait_puts(1) == [(f"{KEYS.root}/a", b"first")]
    sub.close()


# -- record in process, on an in-memory bus ---------------------------------------------------

def publish_until(bus: InMemoryBus, done: threading.Event, size: int = 2000,
                  limit: int = 50_000) -> threading.Thread:
    """A thread putting incompressible payloads under the site until ``done`` (or ``limit``)."""
    def loop() -> None:
        rng = random.Random(5)
        pub = bus.connect()
        try:
            for i in range(limit):
                if done.is_set():
                    return
                pub.put(f"{KEYS.root}/noise/{i % 50}", rng.randbytes(size))
                if i % 100 == 99:
                    done.wait(0.001)  # let the recorder's delivery thread run
        finally:
            pub.close()

    thread = threading.Thread(target=loop, name="test-publisher", daemon=True)
    thread.start()
    return thread


def test_record_stops_at_max_mb_and_says_so(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                            memory_client: InMemoryBus) -> None:
    path = tmp_path / "r.jsonl.gz"
    done = threading.Event()
    publisher = publish_until(memory_client, done)
    try:  # --duration: the command ends even if the bound were never reached
        rc, out, err = run(capsys, "record", "--out", str(path), "--max-mb", "0.05",
                           "--duration", "120")
    finally:
        done.set()
        publisher.join(WAIT_S)
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("recording mine/demo/** from ")
    assert lines[1] == "recording stopped: reached --max-mb 0.05"
    assert lines[2].startswith("recorded ") and str(path) in lines[2]
    assert path.stat().st_size <= 50_000
    with open_recording(path) as rec:
        n = sum(1 for _ in rec.records())
        assert not rec.truncated and rec.trailer is not None
    assert rec.trailer["stopped"] == "max-mb" and rec.trailer["messages"] == n > 0


def test_record_stops_after_duration(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                     memory_client: InMemoryBus) -> None:
    path = tmp_path / "r.jsonl.gz"
    rc, out, err = run(capsys, "record", "--out", str(path), "--duration", "0.3")
    assert rc == 0, err
    assert "recording stopped: reached --duration 0.3 s" in out.splitlines()
    assert out.splitlines()[-1].startswith("recorded 0 messages, 0 liveliness changes in 0.3 s")


def test_record_refuses_to_overwrite_without_force(capsys: pytest.CaptureFixture[str],
                                                   tmp_path: Path,
                                                   memory_client: InMemoryBus) -> None:
    path = tmp_path / "r.jsonl.gz"
    path.write_bytes(b"keep me")
    rc, _, err = run(capsys, "record", "--out", str(path), "--duration", "0.1")
    assert_bad_request(rc, err, "exists", "--force")
    assert path.read_bytes() == b"keep me"
    rc, _, err = run(capsys, "record", "--out", str(path), "--duration", "0.1", "--force")
    assert rc == 0, err
    with open_recording(path) as rec:
        assert rec.header.site == "demo"


@pytest.mark.parametrize(("flags", "says"), [
    (["--site", "bad site"], "not a valid id"),
    (["--prefix", "a/b"], "not a valid id"),
    (["--out", "/nonexistent-dir/x/r.gz"], "cannot write"),
])
def test_record_bad_arguments_are_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                           memory_client: InMemoryBus, flags: list[str],
                                           says: str) -> None:
    argv = ["record", "--out", str(tmp_path / "r.gz"), "--duration", "5", *flags]
    rc, _, err = run(capsys, *argv)
    assert_bad_request(rc, err, says)


# -- dashboard --replay: what does not go with it ---------------------------------------------

@pytest.mark.parametrize(("flags", "says"), [
    (["--speed", "2"], "--speed applies to --replay only"),
    (["--loop"], "--loop applies to --replay only"),
    (["--replay", "{file}", "--zenoh-config", "z.json5"], "--zenoh-config configures"),
    (["--replay", "{file}", "--connect-timeout", "5"], "--connect-timeout configures"),
    (["--replay", "{file}", "--prefix", "other"], "the recording's key prefix is 'mine'"),
])
def test_dashboard_replay_refuses_what_does_not_apply(capsys: pytest.CaptureFixture[str],
                                                      tmp_path: Path, flags: list[str],
                                                      says: str) -> None:
    path = write_recording(tmp_path / "r.gz", [])
    argv = [f.replace("{file}", str(path)) for f in flags]
    rc, _, err = run(capsys, "dashboard", "--port", "0", *argv)
    assert_bad_request(rc, err, says)


# -- over real Zenoh: record, publish, stop, replay --------------------------------------------

def poll_file(path: Path, pred: Callable[[list[Any]], bool], what: str,
              timeout: float = WAIT_S, nudge: Callable[[], None] | None = None) -> list[Any]:
    """Read the recording being written until ``pred(records)``; bounded in time.

    A file being written ends mid-line or mid-stream: it reads as truncated, never fails.
    """
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    records: list[Any] = []
    while time.monotonic() < deadline:
        if nudge is not None:
            nudge()
        try:
            with open_recording(path) as rec:
                records = list(rec.records())
        except RecordingError:
            records = []
        if pred(records):
            return records
        pause.wait(0.1)  # the recorder flushes about once a second: poll the file
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; "
                         f"{len(records)} records so far")


def test_record_and_replay_over_zenoh(tmp_path: Path, zenoh_router: str,
                                      zenoh_client: Callable[[], Any],
                                      cli_process: Callable[..., Any]) -> None:
    path = tmp_path / "shift.jsonl.gz"
    rec = cli_process(["record", "--connect", zenoh_router, "--out", str(path), "--site",
                       "demo", "--connect-timeout", "30"], tmp_path / "record.stderr")
    assert rec.wait_line("recording mine/demo/**", START_S), (rec.lines, rec.stderr())

    pub = zenoh_client()
    probe = f"{KEYS.root}/probe"
    poll_file(path, lambda rs: any(r.key == probe for r in rs), "a probe in the file",
              nudge=lambda: pub.put(probe, b"p"))  # until the recorder's subscription routes
    truck = KEYS.alive_truck("truck-9")
    token = pub.token(truck)
    puts = [(KEYS.truck_state(f"truck-{i}"), truck_state(f"truck-{i}", 10.0 * i, 5.0 * i))
            for i in range(1, 6)]
    puts += [(f"{KEYS.root}/raw/bin", bytes(range(256)) * 4),
             (KEYS.truck_route("truck-1"), json.dumps({"w": list(range(40_000))}).encode())]
    for key, payload in puts:
        pub.put(key, payload)
    token.close()
    poll_file(path, lambda rs: any(r.key == puts[-1][0] for r in rs)
              and any(r.key == truck and r.alive is False for r in rs),
              "the last message and the token's end in the file")
    assert rec.stop(sig=signal.SIGINT) == 0, rec.stderr()
    assert rec.wait_line("stopped", 5.0) is not None, rec.lines
    assert any(line.startswith("recorded ") for line in rec.lines), rec.lines

    with open_recording(path) as recording:
        records = list(recording.records())
        assert not recording.truncated and recording.trailer is not None
    recorded = [(r.key, r.payload) for r in records if r.payload is not None]
    assert [p for p in recorded if p[0] != probe] == puts  # in order, payloads intact
    assert [(r.key, r.alive) for r in records if r.payload is None] == [(truck, True),
                                                                        (truck, False)]
    assert recording.trailer["messages"] == len(recorded)
    assert recording.trailer["dropped"] == 0

    sub, got = zenoh_client(), Collector()
    got.attach(sub)
    settle(pub, sub)  # the router routes to sub's subscriptions now
    proc = subprocess.run([sys.executable, "-m", "dispatcher.cli", "replay", str(path),
                           "--connect", zenoh_router, "--speed", "0", "--connect-timeout",
                           "30"], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1].startswith(f"replayed {len(recorded)} messages, "
                                                   f"2 liveliness changes")
    assert got.wait_puts(len(recorded)) == recorded
    assert got.wait_alive(2) == [(truck, True), (truck, False)]


def test_a_killed_recorder_leaves_a_readable_truncated_file(
        tmp_path: Path, zenoh_router: str, zenoh_client: Callable[[], Any],
        cli_process: Callable[..., Any]) -> None:
    """kill -9 after the messages were flushed (seen in the file): they are all there."""
    path = tmp_path / "killed.jsonl.gz"
    rec = cli_process(["record", "--connect", zenoh_router, "--out", str(path),
                       "--connect-timeout", "30"], tmp_path / "record.stderr")
    assert rec.wait_line("recording mine/demo/**", START_S), (rec.lines, rec.stderr())
    pub = zenoh_client()
    probe = f"{KEYS.root}/probe"
    poll_file(path, lambda rs: any(r.key == probe for r in rs), "a probe in the file",
              nudge=lambda: pub.put(probe, b"p"))
    puts = [(KEYS.truck_state(f"t{i}"), truck_state(f"t{i}", i, i)) for i in range(20)]
    for key, payload in puts:
        pub.put(key, payload)
    poll_file(path, lambda rs: any(r.key == puts[-1][0] for r in rs), "the last put")
    assert rec.stop(sig=signal.SIGKILL) == -signal.SIGKILL
    with open_recording(path) as recording:
        records = list(recording.records())
        assert recording.truncated and recording.trailer is None
    assert [(r.key, r.payload) for r in records if r.key != probe] == puts


def test_replay_stops_cleanly_on_sigint(tmp_path: Path, zenoh_router: str,
                                        cli_process: Callable[..., Any]) -> None:
    path = write_recording(tmp_path / "slow.gz", [
        {"t": float(i), "key": f"{KEYS.root}/tick", "payload": str(i)} for i in range(30)])
    child = cli_process(["replay", str(path), "--connect", zenoh_router, "--loop",
                         "--connect-timeout", "30"], tmp_path / "replay.stderr")
    assert child.wait_line("replaying", START_S), (child.lines, child.stderr())
    assert child.stop(sig=signal.SIGINT) == 0, child.stderr()
    assert child.wait_line("stopped", 5.0) is not None, child.lines
    assert any(line.startswith("replayed ") for line in child.lines), child.lines
    assert "Traceback" not in child.stderr_path.read_text()


# -- dashboard --replay: the page shows the recorded trucks ----------------------------------

def poll_state(url: str, pred: Callable[[dict[str, Any]], bool], what: str) -> dict[str, Any]:
    deadline = time.monotonic() + WAIT_S
    pause = threading.Event()
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = httpx.get(url + "api/state", timeout=5).json()
        if pred(body):
            return body
        pause.wait(0.1)  # polling an HTTP endpoint: there is no event to wait on
    raise AssertionError(f"timed out waiting for {what}; last state: {body}")


def test_dashboard_replay_shows_the_recorded_trucks(tmp_path: Path,
                                                     cli_process: Callable[..., Any]) -> None:
    path = tmp_path / "trucks.jsonl.gz"
    trucks = {f"truck-{i}": (100.0 * i, 50.0 * i) for i in range(1, 4)}
    record_messages(path, [(KEYS.truck_state(t), truck_state(t, x, y))
                           for t, (x, y) in trucks.items()],
                    tokens=[KEYS.alive_truck(t) for t in trucks])
    dash = cli_process(["dashboard", "--replay", str(path), "--port", "0", "--speed", "0"],
                       tmp_path / "dash.stderr")
    line = dash.wait_line("dashboard at http://127.0.0.1:", START_S)
    assert line is not None, (dash.lines, dash.stderr())
    assert "for mine/demo (replay of" in line
    url = line.split("dashboard at ", 1)[1].split(" ", 1)[0]
    body = poll_state(url, lambda b: {t["truck_id"] for t in b["trucks"]} >= set(trucks),
                      "the recorded trucks")
    seen = {t["truck_id"]: t for t in body["trucks"]}
    for truck_id, (x, y) in trucks.items():
        assert (seen[truck_id]["x"], seen[truck_id]["y"]) == (x, y)
        assert seen[truck_id]["status"] == "hauling"
    assert body["site"] == "demo" and body["terrain"] is not None  # the map of the header's site
    assert dash.wait_line("replayed 3 messages, 3 liveliness changes", WAIT_S), dash.lines
    alive = poll_state(url, lambda b: all(t["alive"] for t in b["trucks"]), "held tokens")
    assert len(alive["trucks"]) == 3  # the tokens stay when the file ends
    assert dash.stop(sig=signal.SIGINT) == 0, dash.stderr()
    assert dash.wait_line("stopped", 5.0) is not None, dash.lines
