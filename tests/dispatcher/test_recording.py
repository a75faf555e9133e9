"""dispatcher.recording on in-memory buses: the file, its bounds, reading it back, replaying it.

Timing is asserted on the recorded ``t`` values and on an injected clock, never
on the wall clock; waits are events with timeouts.
"""

from __future__ import annotations

import gzip
import io
import itertools
import json
import random
import threading
from pathlib import Path
from typing import Any

import pytest
from rec_helpers import (
    KEYS,
    WAIT_S,
    Collector,
    delivered,
    gz,
    header_line,
    record_messages,
    truck_state,
    write_recording,
)

from dispatcher.recording import (
    FORMAT,
    Record,
    Recorder,
    RecordingError,
    open_recording,
    replay,
)
from dispatcher.transport import InMemoryBus

BINARY = bytes(range(256))
LARGE = json.dumps({"waypoints": [[i * 1.5, i * 2.25, 400.0 + i] for i in range(6000)]}).encode()


def sample_puts() -> list[tuple[str, bytes]]:
    """Text, binary, empty, non-ASCII, large and nearly-UTF-8 payloads on the site's keys."""
    return [
        (KEYS.truck_state("truck-1"), truck_state("truck-1", 10.0, 20.0)),
        (KEYS.truck_route("truck-1"), LARGE),
        (f"{KEYS.root}/raw/bin", BINARY),
        (f"{KEYS.root}/raw/empty", b""),
        (f"{KEYS.root}/raw/text", "pelle ✓ ü \x00 \"q\"\n".encode()),
        (f"{KEYS.root}/raw/almost", b"ok" + b"\xff" + b"ok"),
        (KEYS.task_status("t-1"), b'{"status":"done"}'),
        (KEYS.truck_state("truck-2"), truck_state("truck-2", 30.0, 40.0)),
    ]


def bad_crc(text: bytes) -> bytes:
    """``text`` gzipped, with its CRC wrong."""
    data = bytearray(gz(text))
    data[-8] ^= 0xFF
    return bytes(data)


def read_all(path: Path) -> tuple[list[Record], Any]:
    with open_recording(path) as rec:
        records = list(rec.records())
        return records, rec


# -- recording -------------------------------------------------------------------------------

def test_every_message_is_recorded_in_order_with_its_payload_and_liveliness(
        tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    puts = sample_puts()
    alive_key, gone_key = KEYS.alive_dispatcher("d1"), KEYS.alive_truck("truck-9")
    summary = record_messages(path, puts, tokens=[alive_key, gone_key], withdraw=[gone_key])
    assert (summary.messages, summary.alive, summary.dropped) == (len(puts), 3, 0)
    assert summary.stopped == "signal" and summary.bytes == path.stat().st_size

    records, rec = read_all(path)
    assert rec.header.keys == KEYS and rec.header.started_utc.tzinfo is not None
    assert not rec.truncated
    assert [(r.key, r.payload) for r in records if r.payload is not None] == puts
    lively = [(r.key, r.alive) for r in records if r.payload is None]
    assert sorted(lively[:2]) == sorted([(alive_key, True), (gone_key, True)])  # at start
    assert lively[2:] == [(gone_key, False)]  # after the puts
    assert records.index(next(r for r in records if r.alive is False)) == len(records) - 1
    times = [r.t for r in records]
    assert times == sorted(times) and times[0] >= 0
    assert rec.trailer == {"end": True, "messages": len(puts), "alive": 3, "dropped": 0,
                           "after_stop": 0, "bytes": rec.trailer["bytes"],
                           "duration_s": rec.trailer["duration_s"], "stopped": "signal"}
    assert 0 < rec.trailer["bytes"] < summary.bytes


def test_the_file_is_the_documented_gzip_json_lines(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    record_messages(path, sample_puts())
    lines = [json.loads(line) for line in gzip.decompress(path.read_bytes()).splitlines()]
    head, body, trailer = lines[0], lines[1:-1], lines[-1]
    assert head["format"] == FORMAT and head["version"] == 1
    assert (head["site"], head["prefix"], head["key_root"]) == ("demo", "mine", "mine/demo")
    assert head["started_utc"].endswith("+00:00")
    by_key = {o["key"]: o for o in body}
    assert by_key[f"{KEYS.root}/raw/bin"]["b64"] is True
    assert "b64" not in by_key[KEYS.truck_state("truck-1")]  # text stays text
    assert json.loads(by_key[KEYS.truck_state("truck-1")]["payload"])["truck_id"] == "truck-1"
    assert by_key[f"{KEYS.root}/raw/almost"]["b64"] is True
    assert trailer["end"] is True and trailer["messages"] == len(body)


def test_only_the_sites_keys_are_recorded(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    summary = record_messages(path, [("mine/other-site/trucks/t1/state", b"{}"),
                                     (KEYS.truck_state("t1"), b"{}"),
                                     ("mine/demo", b"root itself")])
    records, _ = read_all(path)
    assert [r.key for r in records] == [KEYS.truck_state("t1"), "mine/demo"]
    assert summary.messages == 2


# -- bounds ----------------------------------------------------------------------------------

def test_max_bytes_stops_the_writer_says_why_and_holds_the_bound(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    rng = random.Random(7)
    puts = [(f"{KEYS.root}/noise/{i}", rng.randbytes(2000)) for i in range(200)]
    finished = threading.Event()
    bus = InMemoryBus()
    pub = bus.connect()
    recorder = Recorder(path, KEYS, max_bytes=30_000)
    try:
        recorder.start(bus, on_finish=finished.set)
        for key, payload in puts:
            pub.put(key, payload)
        delivered(pub, bus)
        assert finished.wait(WAIT_S) and recorder.finished.is_set()
        summary = recorder.close()
    finally:
        pub.close()
        bus.close()
    assert summary.stopped == "max-mb"
    assert path.stat().st_size == summary.bytes <= 30_000
    assert 0 < summary.messages < len(puts)
    assert summary.messages + summary.dropped + summary.after_stop == len(puts)
    records, rec = read_all(path)
    assert not rec.truncated
    assert [(r.key, r.payload) for r in records] == puts[:summary.messages]
    assert rec.trailer["stopped"] == "max-mb"
    assert rec.trailer["messages"] == summary.messages
    assert rec.trailer["after_stop"] == summary.after_stop


@pytest.mark.parametrize("max_bytes", [1_400, 2_000, 5_000])
def test_the_bound_holds_for_compressible_data_too(tmp_path: Path, max_bytes: int) -> None:
    path = tmp_path / "r.jsonl.gz"
    puts = [(KEYS.truck_state(f"t{i % 7}"), truck_state(f"t{i % 7}", i, i)) for i in range(400)]
    summary = record_messages(path, puts, max_bytes=max_bytes, flush_s=0.0)
    assert summary.stopped == "max-mb"
    assert path.stat().st_size <= max_bytes
    records, rec = read_all(path)
    assert len(records) == summary.messages and rec.trailer["stopped"] == "max-mb"


class GatedFile(io.BytesIO):
    """A file whose writes wait for ``gate`` once ``armed``: the writer thread stalls."""

    def __init__(self) -> None:
        super().__init__()
        self.armed = False
        self.gate = threading.Event()

    def write(self, b: Any) -> int:
        if self.armed:
            assert self.gate.wait(WAIT_S), "the test never opened the gate"
        return super().write(b)


def test_a_full_queue_drops_messages_counts_them_and_the_trailer_says_so() -> None:
    out = GatedFile()
    bus = InMemoryBus()
    pub = bus.connect()
    recorder = Recorder(out, KEYS, queue_items=3, flush_s=0.0)  # flush after every line
    n = 50
    try:
        recorder.start(bus)  # the header is written and flushed here
        out.armed = True  # from now on the writer stalls in its first flush
        for i in range(n):
            pub.put(KEYS.truck_state(f"t{i}"), b'{"i":%d}' % i)
        delivered(pub, bus)  # every put went through the handler: queued or dropped
        out.gate.set()
        summary = recorder.close()
    finally:
        pub.close()
        bus.close()
    assert summary.dropped >= n - 3 - 1  # 3 queued, one being written
    assert summary.messages + summary.dropped == n and summary.after_stop == 0
    lines = gzip.decompress(out.getvalue()).splitlines()
    trailer = json.loads(lines[-1])
    assert trailer["dropped"] == summary.dropped and trailer["messages"] == summary.messages
    assert len(lines) == 1 + summary.messages + 1
    kept = [json.loads(line)["key"] for line in lines[1:-1]]
    assert kept == [KEYS.truck_state(f"t{i}") for i in range(summary.messages)]  # the first


def test_duration_stops_the_recording() -> None:
    out = io.BytesIO()
    bus = InMemoryBus()
    recorder = Recorder(out, KEYS, duration_s=0.2)
    try:
        recorder.start(bus)
        assert recorder.finished.wait(WAIT_S)
        summary = recorder.close()
    finally:
        bus.close()
    assert summary.stopped == "duration" and summary.duration_s == 0.2
    lines = gzip.decompress(out.getvalue()).splitlines()
    assert json.loads(lines[-1])["stopped"] == "duration" and len(lines) == 2


def test_an_unwritable_file_is_a_recording_error(tmp_path: Path) -> None:
    bus = InMemoryBus()
    try:
        with pytest.raises(RecordingError, match="cannot write"):
            Recorder(tmp_path / "no" / "such" / "dir.gz", KEYS).start(bus)
    finally:
        bus.close()


# -- reading a file cut short ---------------------------------------------------------------

@pytest.mark.parametrize("flush_s", [0.0, 1.0])  # a sync point after every line, or few
def test_a_file_cut_anywhere_reads_up_to_its_last_complete_line(tmp_path: Path,
                                                                flush_s: float) -> None:
    full_path = tmp_path / "full.jsonl.gz"
    puts = [(KEYS.truck_state(f"t{i % 5}"), truck_state(f"t{i % 5}", i, 2 * i))
            for i in range(120)] + [(f"{KEYS.root}/raw/bin", BINARY)]
    record_messages(full_path, puts, flush_s=flush_s)
    data = full_path.read_bytes()
    full, _ = read_all(full_path)
    assert len(full) == len(puts)
    rng = random.Random(13)
    cuts = sorted({*range(0, 60), *rng.sample(range(len(data)), 150),
                   *range(len(data) - 30, len(data) + 1)})
    cut_path = tmp_path / "cut.jsonl.gz"
    read_before = 0
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        try:
            rec = open_recording(cut_path)
        except RecordingError as exc:  # only before the header line is complete
            assert read_before == 0, (cut, exc)
            continue
        with rec:
            records = list(rec.records())
        assert records == full[:len(records)], cut  # a prefix, never garbage
        assert len(records) >= read_before, cut  # more of the file, more records
        read_before = len(records)
        assert rec.truncated == (cut < len(data)), cut
        assert rec.lines >= len(records) + 1
    assert read_before == len(puts)


def test_several_gzip_members_read_as_one_stream(tmp_path: Path) -> None:
    path = tmp_path / "m.jsonl.gz"
    first = gz(json.dumps(header_line()).encode() + b"\n")
    second = gz(b'{"t":0.5,"key":"mine/demo/a","payload":"x"}\n'
                           b'{"end":true}\n')
    path.write_bytes(first + second)
    records, rec = read_all(path)
    assert records == [Record(0.5, "mine/demo/a", b"x")] and not rec.truncated


@pytest.mark.parametrize(("content", "says"), [
    (b"", "it is empty"),
    (b"plain text\n", "not a gzip file"),
    (gz(b"not json at all\n"), "line 1: not a JSON line"),
    (gz(b"[1, 2]\n"), "line 1: not a JSON object"),
    (gz(json.dumps(header_line(format="other")).encode() + b"\n"),
     "not a pitdispatch recording"),
    (gz(json.dumps(header_line(version=2)).encode() + b"\n"),
     "format version 2; this pitdispatch reads version 1"),
    (gz(json.dumps(header_line(site="a/b")).encode() + b"\n"), "bad header"),
    (gz(json.dumps(header_line(key_root="x/y")).encode() + b"\n"), "key_root"),
    (gz(json.dumps(header_line(started_utc="soon")).encode() + b"\n"),
     "bad header"),
    (gz(json.dumps(header_line()).encode()), "before its header line"),
    (bad_crc(json.dumps(header_line()).encode() + b"\n"), "corrupt compressed data"),
])
def test_a_file_that_is_not_a_recording_is_refused_at_open(tmp_path: Path, content: bytes,
                                                           says: str) -> None:
    path = tmp_path / "bad.gz"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=says):
        open_recording(path).records()


@pytest.mark.parametrize(("line", "says"), [
    (b"garbage\n", "line 2: not a JSON line"),
    (b'{"t": -1, "key": "mine/demo/a", "payload": ""}\n', "line 2: t must be"),
    (b'{"t": "1", "key": "mine/demo/a", "payload": ""}\n', "line 2: t must be"),
    (b'{"t": 1, "key": "mine/elsewhere/a", "payload": ""}\n', "not a key under"),
    (b'{"t": 1, "key": "mine/demo/*", "payload": ""}\n', "not a key under"),
    (b'{"t": 1, "key": "mine/demo/a", "payload": "!!", "b64": true}\n', "not base64"),
    (b'{"t": 1, "key": "mine/demo/a", "alive": "yes"}\n', "liveliness line"),
    (b'{"t": 1, "key": "mine/demo/a", "payload": 5}\n', "message line"),
    (b'{"t": 1, "key": "mine/demo/a", "payload": "", "extra": 1}\n', "message line"),
])
def test_a_garbage_line_is_a_recording_error_naming_it(tmp_path: Path, line: bytes,
                                                       says: str) -> None:
    path = write_recording(tmp_path / "g.gz", [line])
    with open_recording(path) as rec, pytest.raises(RecordingError, match=says):
        list(rec.records())


def test_data_after_the_trailer_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "after.gz"
    path.write_bytes(gz(json.dumps(header_line()).encode() + b"\n{\"end\":true}\n")
                     + gz(b'{"t":1,"key":"mine/demo/a","payload":""}\n'))
    with open_recording(path) as rec, pytest.raises(RecordingError, match="after the trailer"):
        list(rec.records())


# -- replay ----------------------------------------------------------------------------------

class FakeStop(threading.Event):
    """A stop event whose ``wait`` records the delay and advances a fake clock by it."""

    def __init__(self) -> None:
        super().__init__()
        self.now = 100.0
        self.waits: list[float] = []

    def clock(self) -> float:
        return self.now

    def wait(self, timeout: float | None = None) -> bool:
        assert timeout is not None
        self.waits.append(timeout)
        self.now += timeout
        return self.is_set()


def timed_lines(ts: list[float]) -> list[dict[str, Any]]:
    return [{"t": t, "key": f"{KEYS.root}/seq/{i}", "payload": str(i)} for i, t in enumerate(ts)]


@pytest.mark.parametrize("speed", [1.0, 4.0, 0.5])
def test_replay_keeps_the_recorded_spacing_divided_by_speed(tmp_path: Path,
                                                            speed: float) -> None:
    ts = [2.0, 2.0, 2.5, 4.0, 10.0, 10.25]
    path = write_recording(tmp_path / "t.gz", timed_lines(ts))
    bus = InMemoryBus()
    sink, got = bus.connect(), Collector()
    got.attach(sink)
    stop = FakeStop()
    try:
        summary = replay(path, bus, stop, speed=speed, clock=stop.clock)
        received = got.wait_puts(len(ts))
    finally:
        sink.close()
        bus.close()
    gaps = [b - a for a, b in itertools.pairwise(ts) if b > a]
    assert stop.waits == pytest.approx([g / speed for g in gaps])  # the 2 s before t0 skipped
    assert [k for k, _ in received] == [f"{KEYS.root}/seq/{i}" for i in range(len(ts))]
    assert summary.messages == len(ts) and summary.span_s == pytest.approx(8.25)
    assert summary.elapsed_s == pytest.approx(8.25 / speed)
    assert not summary.stopped and not summary.truncated


def test_replay_at_speed_0_never_waits(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "t.gz", timed_lines([0.0, 5.0, 3600.0]))
    bus = InMemoryBus()
    stop = FakeStop()
    try:
        summary = replay(path, bus, stop, speed=0, clock=stop.clock)
    finally:
        bus.close()
    assert stop.waits == [] and summary.messages == 3 and summary.span_s == 3600.0


class SlowOnce(InMemoryBus):
    """Its put of ``.../1`` takes 1.5 s of the fake clock."""

    def __init__(self, stop: FakeStop) -> None:
        super().__init__()
        self.stop = stop

    def put(self, key: str, payload: bytes) -> None:
        super().put(key, payload)
        if key.endswith("/1"):
            self.stop.now += 1.5


def test_a_late_message_is_published_at_once_and_the_schedule_does_not_drift(
        tmp_path: Path) -> None:
    path = write_recording(tmp_path / "t.gz", timed_lines([0.0, 1.0, 2.0, 3.0]))
    stop = FakeStop()
    bus = SlowOnce(stop)
    try:
        replay(path, bus, stop, speed=1.0, clock=stop.clock)
    finally:
        bus.close()
    # due at 1, 2, 3 s: published at 1 (until 2.5); the one due at 2 at once; then 0.5 s
    assert stop.waits == pytest.approx([1.0, 0.5])


def test_replay_round_trip_payloads_keys_and_tokens(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    puts = sample_puts()
    truck = KEYS.alive_truck("truck-9")
    record_messages(path, puts, tokens=[truck], withdraw=[truck])
    bus = InMemoryBus()
    player, got = bus.connect(), Collector()
    got.attach(bus)
    try:
        summary = replay(path, player, threading.Event(), speed=0)
        received = got.wait_puts(len(puts))
        alive = got.wait_alive(2)
    finally:
        player.close()
        bus.close()
    assert received == puts
    assert alive == [(truck, True), (truck, False)]
    assert (summary.messages, summary.alive, summary.passes) == (len(puts), 2, 1)


def test_hold_tokens_leaves_the_last_tokens_to_the_bus(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "a.gz", [
        {"t": 0.0, "key": KEYS.alive_dispatcher("d1"), "alive": True}])
    bus = InMemoryBus()
    player, got = bus.connect(), Collector()
    got.attach(bus)
    try:
        replay(path, player, threading.Event(), speed=0, hold_tokens=True)
        assert got.wait_alive(1) == [(KEYS.alive_dispatcher("d1"), True)]
        player.close()  # the bus withdraws what was held
        assert got.wait_alive(2)[1] == (KEYS.alive_dispatcher("d1"), False)
    finally:
        player.close()
        bus.close()


def test_loop_plays_again_until_stopped_and_an_empty_file_ends_it(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "l.gz", timed_lines([0.0, 0.1]))
    bus = InMemoryBus()
    stop = threading.Event()
    counted: list[int] = []

    def count(_k: str, _p: bytes) -> None:
        counted.append(1)
        if len(counted) >= 6:
            stop.set()

    sub = bus.connect()
    sub.subscribe(f"{KEYS.root}/**", count)
    try:
        summary = replay(path, bus, stop, speed=0, loop=True)
        assert summary.stopped and summary.passes >= 3 and summary.messages >= 6
        empty = write_recording(tmp_path / "e.gz", [])
        once = replay(empty, bus, threading.Event(), speed=0, loop=True)
        assert (once.passes, once.messages, once.stopped) == (1, 0, False)
    finally:
        sub.close()
        bus.close()


def test_replay_reads_the_header_before_publishing_anything(tmp_path: Path) -> None:
    path = tmp_path / "v2.gz"
    path.write_bytes(gz(json.dumps(header_line(version=2)).encode() + b"\n"))
    bus = InMemoryBus()
    started: list[object] = []
    try:
        with pytest.raises(RecordingError, match="version 2"):
            replay(path, bus, threading.Event(), on_start=started.append)
    finally:
        bus.close()
    assert started == []


def test_replay_of_a_truncated_file_plays_what_it_holds_and_says_so(tmp_path: Path) -> None:
    full = tmp_path / "f.gz"
    record_messages(full, sample_puts(), flush_s=0.0)
    data = full.read_bytes()
    cut = tmp_path / "c.gz"
    cut.write_bytes(data[: len(data) * 2 // 3])
    bus = InMemoryBus()
    try:
        summary = replay(cut, bus, threading.Event(), speed=0)
    finally:
        bus.close()
    assert summary.truncated and 0 < summary.messages < len(sample_puts())


@pytest.mark.parametrize("speed", [-1.0, float("nan"), float("inf")])
def test_replay_refuses_a_speed_below_0_or_not_finite(tmp_path: Path, speed: float) -> None:
    path = write_recording(tmp_path / "s.gz", [])
    bus = InMemoryBus()
    try:
        with pytest.raises(ValueError, match="speed"):
            replay(path, bus, threading.Event(), speed=speed)
    finally:
        bus.close()


def test_lines_that_inflate_far_beyond_a_read_come_back_whole(tmp_path: Path) -> None:
    """A few kilobytes of file that inflate to megabytes: read in bounded pieces, all of it."""
    path = tmp_path / "big.jsonl.gz"
    big = b"a" * 5_000_000
    puts = [(f"{KEYS.root}/big/{i}", big) for i in range(3)] + [(f"{KEYS.root}/end", b"!")]
    record_messages(path, puts)
    assert path.stat().st_size < 100_000
    records, rec = read_all(path)
    assert [(r.key, r.payload) for r in records] == puts and not rec.truncated
