"""Record a site's bus traffic to a file, and play it back (``pitdispatch record``/``replay``).

Everything here works over the :class:`~dispatcher.transport.bus.Bus` seam
(``subscribe``, ``watch_alive``, ``put``, ``token``), so it runs on a Zenoh
session or an in-memory bus alike and never imports zenoh.

:class:`Recorder`
    subscribes to ``{prefix}/{site}/**`` and to the liveliness tokens under
    ``{prefix}/{site}/alive/**``; its bus handlers only stamp and enqueue into
    a queue bounded in items and bytes (a full queue drops the message and
    counts it); a writer thread writes the file, flushes it within a second
    of each line, and stops at ``max_bytes`` (compressed bytes) or ``duration_s``.
:func:`open_recording`
    reads a file back, header first; a file cut short anywhere (a killed
    recorder, a full disk, a copy in progress) reads up to its last complete
    line and says it was truncated.
:func:`replay`
    publishes a recording on its keys with the recorded spacing divided by
    ``speed`` (0: as fast as possible), declaring and withdrawing the recorded
    liveliness tokens at their times.

File format
-----------
gzip-compressed JSON Lines (UTF-8), one object a line::

    {"format":"pitdispatch-recording","version":1,"site":"demo","prefix":"mine",
     "key_root":"mine/demo","started_utc":"2026-12-24T06:00:00.000000+00:00"}
    {"t":0.000412,"key":"mine/demo/alive/dispatchers/dispatcher-1","alive":true}
    {"t":0.512,"key":"mine/demo/trucks/truck-1/state","payload":"{\\"schema_version\\":1,...}"}
    {"t":0.73,"key":"mine/demo/x/y","payload":"AAH/","b64":true}
    {"end":true,"messages":2,"alive":1,"dropped":0,"after_stop":0,"bytes":1234,
     "duration_s":5.2,"stopped":"signal"}

``t`` is the receive time in seconds since ``started_utc`` on the monotonic
clock (the wall-clock time of a line is ``started_utc + t``); ``payload`` is
the UTF-8 text of the payload when it decodes, else its base64 with
``"b64":true``; ``alive`` lines are liveliness changes (the tokens alive when
the recording starts come first, at ``t`` near 0). The trailer counts the
messages and liveliness changes written, the messages ``dropped`` (the queue
was full) and ``after_stop`` (arrived after a bound stopped the writer),
and ``bytes``, the compressed size of the file before the trailer.

Notes
-----
- Only puts and liveliness are recorded: queries and their replies (route
  requests) are not, since a subscriber never sees them. A put's encoding and
  other metadata are not kept.
- The file is bounded: ``max_bytes`` is a hard cap on its compressed size
  (the writer flushes early when the compressor's worst case would pass it;
  the trailer and gzip footer fit in a reserve kept for them).
- The writer flushes with ``Z_SYNC_FLUSH`` within ``flush_s`` (1 s) of the
  oldest line not flushed yet: a ``kill -9`` loses at most that much, and the
  operating system keeps what was flushed. A power loss can lose more (there is no ``fsync``).
- Replaying onto a live site's router mixes old messages and tokens with the
  live ones (dispatchers and trucks that see them act on them): replay into a
  router of its own, or use ``pitdispatch dashboard --replay``.
- Replay re-stamps nothing: headers keep their recorded stamps and sequence
  numbers. A ``loop`` starts every pass with the first message again, so a
  dashboard sees a dispatcher's uptime fall back (a restart) at each pass.
"""

from __future__ import annotations

import base64
import binascii
import gzip
import io
import json
import logging
import math
import os
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from types import TracebackType
from typing import Any, BinaryIO

from dispatcher.errors import BadRequest
from dispatcher.protocol import Keys
from dispatcher.transport.bus import Bus, Closeable, key_matches

__all__ = [
    "FORMAT",
    "VERSION",
    "PlaySummary",
    "Record",
    "RecordSummary",
    "Recorder",
    "Recording",
    "RecordingError",
    "RecordingHeader",
    "open_recording",
    "replay",
]

log = logging.getLogger(__name__)

FORMAT = "pitdispatch-recording"
"""The header's ``format``."""
VERSION = 1
"""The header's ``version``: the one this module writes and reads."""

_RESERVE = 1024
"""Bytes kept below ``max_bytes`` for the trailer line, the last flush and the gzip footer."""
_READ = 64 * 1024
"""Compressed bytes read at a time."""
_INFLATE = 1024 * 1024
"""Decompressed bytes produced at a time (a small file cannot inflate without bound)."""
_MAX_LINE = 64 * 1024 * 1024
"""A longer line is not a recording's (a payload's base64 is at most this)."""
_IDLE_S = 0.5
"""The longest the writer waits for a message before it looks at the clock again."""
_JOIN_S = 60.0
"""How long :meth:`Recorder.close` waits for the writer to write what is queued."""
_GZIP = 16 + zlib.MAX_WBITS
"""zlib's ``wbits`` for the gzip container."""


class RecordingError(BadRequest):
    """A file that is not a recording this module can read (or cannot be opened, or written).

    A :class:`~dispatcher.errors.BadRequest`: the CLI prints it as
    ``pitdispatch: error [bad_request]: ...``.
    """


# -- records ------------------------------------------------------------------------------

@dataclass(frozen=True)
class RecordingHeader:
    """The first line of a recording: what site, and when it started."""

    site: str
    prefix: str
    started_utc: datetime
    version: int = VERSION

    @property
    def keys(self) -> Keys:
        """The recorded site's key layout."""
        return Keys(self.prefix, self.site)

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": self.version, "site": self.site,
                "prefix": self.prefix, "key_root": self.keys.root,
                "started_utc": self.started_utc.isoformat(timespec="microseconds")}


@dataclass(frozen=True)
class Record:
    """One recorded line: a put (``payload``) or a liveliness change (``alive``), at ``t``."""

    t: float
    key: str
    payload: bytes | None = None
    alive: bool | None = None

    def to_json(self) -> dict[str, Any]:
        """The line's object: ``payload`` as UTF-8 text when it decodes, else base64."""
        obj: dict[str, Any] = {"t": round(self.t, 6), "key": self.key}
        if self.payload is None:
            obj["alive"] = bool(self.alive)
            return obj
        try:
            obj["payload"] = self.payload.decode("utf-8")
        except UnicodeDecodeError:
            obj["payload"] = base64.b64encode(self.payload).decode("ascii")
            obj["b64"] = True
        return obj


def _line(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, ensure_ascii=False, separators=(",", ":"),
                      allow_nan=False).encode("utf-8") + b"\n"


# -- writing ------------------------------------------------------------------------------

class _Counting(io.RawIOBase):
    """The file under the gzip stream: counts the compressed bytes written."""

    def __init__(self, raw: BinaryIO) -> None:
        super().__init__()
        self.raw = raw
        self.count = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        n = self.raw.write(b)
        n = len(b) if n is None else n
        self.count += n
        return n

    def flush(self) -> None:
        self.raw.flush()


def _deflate_bound(n: int) -> int:
    """The most compressed bytes ``n`` bytes can become (zlib's ``deflateBound``, rounded up)."""
    return n + (n >> 12) + (n >> 14) + (n >> 25) + 64


class _Sink:
    """The gzip stream of a recording, bounded at ``max_bytes`` compressed bytes.

    :meth:`write` refuses a line that could take the file past the bound once
    compressed, flushing first when only the compressor's pending bytes are
    in doubt, so the bound holds however well (or badly) the data compress.
    """

    def __init__(self, raw: BinaryIO, max_bytes: int) -> None:
        self._file = _Counting(raw)
        self._gz = gzip.GzipFile(fileobj=self._file, mode="wb", compresslevel=6)
        self.max_bytes = max_bytes
        self._pending = 0  # bytes given to the compressor since its last flush

    @property
    def written(self) -> int:
        """Compressed bytes handed to the file so far."""
        return self._file.count

    @property
    def pending(self) -> int:
        """Bytes written since the last flush (not yet readable from the file)."""
        return self._pending

    def fits(self, n: int) -> bool:
        return self._file.count + _deflate_bound(self._pending + n) + _RESERVE <= self.max_bytes

    def write(self, line: bytes) -> bool:
        """Write ``line`` if the file stays within the bound; False (nothing written) if not."""
        if not self.fits(len(line)):
            if self._pending:
                self.flush()
            if not self.fits(len(line)):
                return False
        self._gz.write(line)
        self._pending += len(line)
        return True

    def flush(self) -> None:
        """Everything so far out to the operating system, readable (``Z_SYNC_FLUSH``)."""
        if self._pending:
            self._gz.flush(zlib.Z_SYNC_FLUSH)
            self._pending = 0

    def close(self, trailer: bytes) -> int:
        """Write ``trailer`` (past the bound: its reserve), end the gzip stream; the file's size."""
        self._gz.write(trailer)
        self._gz.close()
        self._file.flush()
        return self._file.count


_Item = tuple[float, str, bytes | None, bool | None]


class _Queue:
    """What the bus handlers hand to the writer: bounded in items and bytes, never blocking.

    A message that does not fit is dropped and counted; once :meth:`refuse`
    was called (a bound stopped the writer) messages are counted as
    ``after_stop`` instead. A single message larger than ``max_bytes`` is
    still taken when the queue is empty.
    """

    def __init__(self, max_items: int, max_bytes: int, clock: Callable[[], float],
                 t0: float) -> None:
        self._items: deque[_Item] = deque()
        self._bytes = 0
        self._max_items = max_items
        self._max_bytes = max_bytes
        self._clock = clock
        self._t0 = t0
        self._cond = threading.Condition()
        self._closed = False
        self._refusing = False
        self.dropped = 0
        self.after_stop = 0

    def offer(self, key: str, payload: bytes | None, alive: bool | None) -> None:
        size = len(key) + (len(payload) if payload is not None else 0)
        with self._cond:  # stamped under the lock: the queue's order is the stamps' order
            if self._refusing or self._closed:
                self.after_stop += 1
                return
            if len(self._items) >= self._max_items or (
                    self._items and self._bytes + size > self._max_bytes):
                self.dropped += 1
                return
            self._items.append((self._clock() - self._t0, key, payload, alive))
            self._bytes += size
            self._cond.notify()

    def take(self, timeout: float) -> _Item | None:
        """The next item, waiting up to ``timeout``; None when there is none (yet, or any more)."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            if not self._items:
                return None
            item = self._items.popleft()
            self._bytes -= len(item[1]) + (len(item[2]) if item[2] is not None else 0)
            return item

    @property
    def closed_and_empty(self) -> bool:
        with self._cond:
            return self._closed and not self._items

    def close(self) -> None:
        """No more items will come: the writer drains what is queued and ends."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def refuse(self) -> None:
        """The writer stopped: what is queued and what comes count as ``after_stop``."""
        with self._cond:
            self._refusing = True
            self.after_stop += len(self._items)
            self._items.clear()
            self._bytes = 0


@dataclass(frozen=True)
class RecordSummary:
    """What a recording holds, as its trailer says, and why it stopped.

    ``stopped`` is ``"signal"`` (:meth:`Recorder.close` was called first),
    ``"max-mb"``, ``"duration"`` or ``"error"`` (then ``error`` says what).
    """

    path: str
    messages: int
    alive: int
    dropped: int
    after_stop: int
    bytes: int
    duration_s: float
    stopped: str
    error: str | None = None


class Recorder:
    """Record the puts and liveliness of one site's keys on a bus into a gzip JSON Lines file.

    Parameters
    ----------
    out
        The file to write (created or truncated by :meth:`start`), or an open
        binary file (left open by :meth:`close`).
    keys
        The site: everything under ``keys.root`` is recorded.
    max_bytes
        The file's compressed size at most; the writer stops when the next
        message would pass it.
    duration_s
        Stop after this long (None: until :meth:`close`).
    queue_items, queue_bytes
        The queue between the bus handlers and the writer; a message that does
        not fit is dropped and counted (``dropped`` in the trailer).
    flush_s
        The longest a written line waits to be flushed to the file (0: after
        every line).
    clock, now
        The monotonic clock of ``t`` and the wall clock of the header (injected
        for tests).

    Notes
    -----
    The constructor only stores. :meth:`start` opens the file, writes the
    header and flushes it, starts the writer thread (``recorder-writer``) and
    subscribes. The bus handlers only stamp and enqueue. When a bound is
    reached, the writer stops writing, :attr:`finished` is set and
    ``on_finish`` (given to :meth:`start`) is called on the writer's thread;
    the caller then calls :meth:`close`, which withdraws the subscriptions,
    lets the writer write what is queued (unless a bound stopped it), writes
    the trailer and returns the :class:`RecordSummary`. A write error (a full
    disk) stops the writer the same way, with ``stopped="error"``.
    """

    def __init__(self, out: str | os.PathLike[str] | BinaryIO, keys: Keys, *,
                 max_bytes: int = 256_000_000, duration_s: float | None = None,
                 queue_items: int = 10_000, queue_bytes: int = 64 * 1024 * 1024,
                 flush_s: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 now: Callable[[], datetime] = lambda: datetime.now(UTC)) -> None:
        if queue_items < 1 or queue_bytes < 1:
            raise ValueError("queue_items and queue_bytes must be >= 1")
        if duration_s is not None and not duration_s >= 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        self.out = out
        self.keys = keys
        self.max_bytes = int(max_bytes)
        self.duration_s = duration_s
        self.queue_items = queue_items
        self.queue_bytes = queue_bytes
        self.flush_s = float(flush_s)
        self.clock = clock
        self.now = now
        self.finished = threading.Event()
        """Set when the writer stopped on its own: a bound was reached, or a write failed."""
        self._raw: BinaryIO | None = None
        self._sink: _Sink | None = None
        self._queue: _Queue | None = None
        self._thread: threading.Thread | None = None
        self._handles: list[Closeable] = []
        self._on_finish: Callable[[], None] | None = None
        self._t0 = 0.0
        self._unflushed_since: float | None = None  # when the oldest unflushed line was written
        self._started: datetime | None = None
        self._messages = 0
        self._alive = 0
        self._stopped: str | None = None
        self._error: str | None = None
        self._summary: RecordSummary | None = None

    @property
    def path(self) -> str:
        """The file's name (``<stream>`` for an open file without one)."""
        if isinstance(self.out, str | os.PathLike):
            return os.fspath(self.out)
        return str(getattr(self.out, "name", "<stream>"))

    @property
    def header(self) -> RecordingHeader:
        """The header written at :meth:`start` (its time is set there)."""
        if self._started is None:
            raise RuntimeError("the Recorder was not started")
        return RecordingHeader(self.keys.site, self.keys.prefix, self._started)

    def start(self, bus: Bus, *, on_finish: Callable[[], None] | None = None) -> None:
        """Open the file, write the header, start the writer, subscribe on ``bus``.

        Raises
        ------
        RecordingError
            The file cannot be created or written.
        """
        if self._thread is not None:
            raise RuntimeError("a Recorder starts once")
        self._on_finish = on_finish
        try:
            self._raw = (open(self.out, "wb")  # noqa: SIM115  (closed in close())
                         if isinstance(self.out, str | os.PathLike) else self.out)
            self._t0, self._started = self.clock(), self.now()
            self._sink = _Sink(self._raw, self.max_bytes)
            if not self._sink.write(_line(self.header.to_json())):
                raise OSError("the limit is smaller than the header")
            self._sink.flush()
        except OSError as exc:
            self._close_raw()
            raise RecordingError(f"cannot write {self.path}: {exc.strerror or exc}") from exc
        self._queue = _Queue(self.queue_items, self.queue_bytes, self.clock, self._t0)
        self._thread = threading.Thread(target=self._write_loop, name="recorder-writer",
                                        daemon=True)
        self._thread.start()
        root = self.keys.root
        try:
            self._handles.append(bus.watch_alive(f"{root}/alive/**", self.on_alive))
            self._handles.append(bus.subscribe(f"{root}/**", self.on_put))
        except BaseException:  # a closed bus, a refused key: leave nothing running
            self.close()
            raise
        log.info("recording %s/** to %s", root, self.path)

    # -- the bus handlers: stamp and enqueue, nothing else ----------------------------------
    def on_put(self, key: str, payload: bytes) -> None:
        """The subscription's handler (the bus's thread): enqueue, or count a drop."""
        if self._queue is not None:
            self._queue.offer(key, bytes(payload), None)

    def on_alive(self, key: str, alive: bool) -> None:
        """The liveliness handler (the bus's thread): enqueue, or count a drop."""
        if self._queue is not None:
            self._queue.offer(key, None, alive)

    # -- the writer thread --------------------------------------------------------------
    def _write_loop(self) -> None:
        """Write what the queue gives; flush once the oldest unflushed line is ``flush_s`` old."""
        assert self._queue is not None and self._sink is not None
        queue, sink = self._queue, self._sink
        try:
            while True:
                now = self.clock()
                if self.duration_s is not None and now - self._t0 >= self.duration_s:
                    while (item := queue.take(0.0)) is not None:  # what came in time
                        if not self._write_item(item):
                            return
                    self._finish("duration")
                    return
                item = queue.take(self._timeout(now))
                if item is not None:
                    if not self._write_item(item):
                        return
                    if self._unflushed_since is None:
                        self._unflushed_since = self.clock()
                elif queue.closed_and_empty:
                    return
                since = self._unflushed_since
                if since is not None and self.clock() - since >= self.flush_s:
                    sink.flush()
                    self._unflushed_since = None
        except (OSError, ValueError) as exc:  # ValueError: the file was closed under it
            self._error = f"cannot write {self.path}: {getattr(exc, 'strerror', None) or exc}"
            self._finish("error")

    def _timeout(self, now: float) -> float:
        """How long the writer may wait for the next item: until a flush or the end is due."""
        timeout = _IDLE_S
        if self._unflushed_since is not None:
            timeout = min(timeout, max(0.0, self._unflushed_since + self.flush_s - now))
        if self.duration_s is not None:
            timeout = min(timeout, max(0.0, self._t0 + self.duration_s - now))
        return timeout

    def _write_item(self, item: _Item) -> bool:
        """Write one item; False when a bound stopped the writer (which is then finished)."""
        assert self._sink is not None
        t, key, payload, alive = item
        if self.duration_s is not None and t > self.duration_s:
            self._finish("duration", unwritten=1)
            return False
        if not self._sink.write(_line(Record(t, key, payload, alive).to_json())):
            self._finish("max-mb", unwritten=1)
            return False
        if payload is None:
            self._alive += 1
        else:
            self._messages += 1
        return True

    def _finish(self, why: str, unwritten: int = 0) -> None:
        """The writer stops on its own: refuse further messages, tell the owner."""
        assert self._queue is not None
        self._stopped = why
        self._queue.refuse()
        self._queue.after_stop += unwritten
        self.finished.set()
        log.info("recording of %s stopped: %s", self.keys.root, why)
        if self._on_finish is not None:
            self._on_finish()

    # -- the end --------------------------------------------------------------------------
    def close(self) -> RecordSummary:
        """Unsubscribe, write what is queued, the trailer, close the file; idempotent.

        Returns
        -------
        RecordSummary
            The trailer's counts and why the recording stopped.
        """
        if self._summary is not None:
            return self._summary
        if self._thread is None or self._queue is None or self._sink is None:
            raise RuntimeError("the Recorder was not started")
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()
        self._queue.close()
        self._thread.join(timeout=_JOIN_S)
        if self._thread.is_alive():  # stuck in a write: the file is left as it is
            self._stopped = "error"
            self._error = f"writing {self.path} did not finish within {_JOIN_S:g} s"
        queue, sink = self._queue, self._sink
        size = sink.written
        stopped = self._stopped or "signal"
        duration = max(0.0, self.clock() - self._t0)
        if self.duration_s is not None and stopped == "duration":
            duration = self.duration_s
        trailer = {"end": True, "messages": self._messages, "alive": self._alive,
                   "dropped": queue.dropped, "after_stop": queue.after_stop, "bytes": size,
                   "duration_s": round(duration, 3), "stopped": stopped}
        try:
            if stopped != "error":
                sink.flush()
                trailer["bytes"] = size = sink.written
                size = sink.close(_line(trailer))
        except OSError as exc:
            stopped, self._error = "error", f"cannot write {self.path}: {exc.strerror or exc}"
        finally:
            self._close_raw()
        self._summary = RecordSummary(
            path=self.path, messages=self._messages, alive=self._alive, dropped=queue.dropped,
            after_stop=queue.after_stop, bytes=size, duration_s=duration, stopped=stopped,
            error=self._error)
        return self._summary

    def _close_raw(self) -> None:
        if self._raw is not None and isinstance(self.out, str | os.PathLike):
            try:
                self._raw.close()
            except OSError:
                log.warning("closing %s failed", self.path, exc_info=True)
        self._raw = None


# -- reading ------------------------------------------------------------------------------

class _Lines:
    """The complete lines of a gzip stream, however it ends.

    Several gzip members one after another read as one stream (as ``gzip``
    does). At the end, :attr:`truncated` says whether the stream stopped
    before its end (the last member unfinished, or a last line without its
    newline, which is left out).
    """

    def __init__(self, raw: BinaryIO, name: str) -> None:
        self._raw = raw
        self._name = name
        self.truncated = False
        self.count = 0  # lines given so far

    def __iter__(self) -> Iterator[bytes]:
        first = self._raw.read(2)
        if first != b"\x1f\x8b":
            raise RecordingError(f"{self._name} is not a recording: "
                                 f"{'it is empty' if not first else 'not a gzip file'}")
        inflate = zlib.decompressobj(_GZIP)
        data, rest, in_member, more_out = first, b"", True, False
        while True:
            if not data and not more_out:
                data = self._raw.read(_READ)
                if not data:
                    break
            if not in_member:
                inflate, in_member = zlib.decompressobj(_GZIP), True
            try:
                chunk = inflate.decompress(data, _INFLATE)
            except zlib.error as exc:
                raise RecordingError(f"{self._name}: corrupt compressed data after line "
                                     f"{self.count}: {exc}") from exc
            more_out = len(chunk) == _INFLATE and not inflate.eof  # zlib may hold more
            data = inflate.unconsumed_tail
            if inflate.eof:
                data, in_member = inflate.unused_data, False
                if not data.strip(b"\0"):  # gzip's trailing zero padding
                    data = b""
            rest = yield from self._split(rest + chunk)
        self.truncated = in_member or bool(rest)

    def _split(self, text: bytes) -> Generator[bytes, None, bytes]:
        """Yield the complete lines of ``text``; return what follows the last newline."""
        *lines, rest = text.split(b"\n")
        for line in lines:
            self.count += 1
            yield line
        if len(rest) > _MAX_LINE:
            raise RecordingError(f"{self._name}: line {self.count + 1} is longer than "
                                 f"{_MAX_LINE} bytes: not a recording")
        return rest


def _fail(name: str, lineno: int, why: str) -> RecordingError:
    return RecordingError(f"{name}: line {lineno}: {why}")


def _parse(line: bytes, name: str, lineno: int) -> dict[str, Any]:
    try:
        obj = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise _fail(name, lineno, "not a JSON line (garbage, or not a recording)") from None
    if not isinstance(obj, dict):
        raise _fail(name, lineno, "not a JSON object")
    return obj


def _header(obj: dict[str, Any], name: str) -> RecordingHeader:
    if obj.get("format") != FORMAT:
        raise RecordingError(f"{name} is not a pitdispatch recording (its first line has "
                             f"format {obj.get('format')!r}, not {FORMAT!r})")
    version = obj.get("version")
    if version != VERSION or isinstance(version, bool):
        raise RecordingError(f"{name} is a recording of format version {version!r}; this "
                             f"pitdispatch reads version {VERSION}")
    try:
        keys = Keys(str(obj.get("prefix")), str(obj.get("site")))
        started = datetime.fromisoformat(str(obj.get("started_utc")))
    except ValueError as exc:
        raise _fail(name, 1, f"bad header: {exc}") from None
    if started.tzinfo is None:
        raise _fail(name, 1, "bad header: started_utc has no time zone")
    if obj.get("key_root") != keys.root:
        raise _fail(name, 1, f"bad header: key_root {obj.get('key_root')!r} is not "
                             f"{keys.root!r}")
    return RecordingHeader(keys.site, keys.prefix, started.astimezone(UTC), version)


def _record(obj: dict[str, Any], root: str, name: str, lineno: int) -> Record:
    t, key = obj.get("t"), obj.get("key")
    if isinstance(t, bool) or not isinstance(t, int | float) or not (math.isfinite(t)
                                                                      and t >= 0):
        raise _fail(name, lineno, f"t must be a number of seconds >= 0, got {t!r}")
    if not isinstance(key, str) or not key_matches(f"{root}/**", key) or any(
            c in key for c in "*$#?") or "//" in key or key.endswith("/"):
        raise _fail(name, lineno, f"key {key!r} is not a key under {root!r}")
    if "alive" in obj:
        if set(obj) != {"t", "key", "alive"} or not isinstance(obj["alive"], bool):
            raise _fail(name, lineno, "a liveliness line has t, key and alive (true/false)")
        return Record(float(t), key, alive=obj["alive"])
    text, b64 = obj.get("payload"), obj.get("b64", False)
    if not isinstance(text, str) or not isinstance(b64, bool) or not set(obj) <= {
            "t", "key", "payload", "b64"}:
        raise _fail(name, lineno, "a message line has t, key, payload (and b64)")
    if not b64:
        return Record(float(t), key, text.encode("utf-8"))
    try:
        return Record(float(t), key, base64.b64decode(text, validate=True))
    except (binascii.Error, ValueError):
        raise _fail(name, lineno, "payload is not base64") from None


class Recording:
    """A recording opened for reading (:func:`open_recording`): its header, then its records.

    Attributes
    ----------
    header
        The first line.
    trailer
        The last line's object once :meth:`records` has read it (None before,
        and for a file that ends early).
    truncated
        After :meth:`records` ran out: the file ended before its trailer or
        in the middle of a line or gzip stream (what came before was read).
    lines
        Lines read so far, the header included (the number of the last good line).

    Notes
    -----
    The file is read as it is iterated, ``_READ`` bytes at a time; a line must
    be complete (end with a newline) to count. A line that is not what a
    recording holds raises :class:`RecordingError` naming it, when it is
    reached (records before it have been given already).
    """

    def __init__(self, raw: BinaryIO, name: str) -> None:
        self.name = name
        self._raw = raw
        self._lines = _Lines(raw, name)
        self._it = iter(self._lines)
        self.trailer: dict[str, Any] | None = None
        self.truncated = False
        try:
            first = next(self._it)
        except StopIteration:
            raise RecordingError(f"{name} ends before its header line is complete (cut "
                                 f"short, or not a recording)") from None
        self.header = _header(_parse(first, name, 1), name)
        self._reading = False

    @property
    def lines(self) -> int:
        return self._lines.count

    def records(self) -> Iterator[Record]:
        """The recorded messages and liveliness changes, in file order (once).

        Raises
        ------
        RecordingError
            At a line that is garbage, or data after the trailer.
        """
        if self._reading:
            raise RuntimeError("a Recording's records are read once")
        self._reading = True
        root = self.header.keys.root
        for line in self._it:
            n = self._lines.count
            obj = _parse(line, self.name, n)
            if self.trailer is not None:
                raise _fail(self.name, n, "data after the trailer line")
            if obj.get("end") is True:
                self.trailer = obj
                continue
            yield _record(obj, root, self.name, n)
        self.truncated = self._lines.truncated or self.trailer is None

    def close(self) -> None:
        self._raw.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open the recording at ``path`` and read its header (close it, or use ``with``).

    Raises
    ------
    RecordingError
        The file cannot be read, is not gzip, or its first line is not the
        header of a recording of :data:`VERSION`.
    """
    name = os.fspath(path)
    try:
        raw = open(path, "rb")  # noqa: SIM115  (the Recording closes it)
    except OSError as exc:
        raise RecordingError(f"cannot read {name}: {exc.strerror or exc}") from exc
    try:
        return Recording(raw, name)
    except BaseException:
        raw.close()
        raise


# -- playing ------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlaySummary:
    """What :func:`replay` published.

    ``span_s`` is the recorded time from the first line to the last of the
    last pass; ``elapsed_s`` the wall time it all took; ``truncated`` whether
    the file ended early (what it holds was played); ``stopped`` whether the
    stop event ended it.
    """

    path: str
    messages: int
    alive: int
    passes: int
    span_s: float
    elapsed_s: float
    speed: float
    truncated: bool
    lines: int
    stopped: bool


@dataclass
class _Pass:
    messages: int = 0
    alive: int = 0
    span_s: float = 0.0
    truncated: bool = False
    lines: int = 0
    stopped: bool = False


def replay(path: str | os.PathLike[str], bus: Bus, stop: threading.Event, *,
           speed: float = 1.0, loop: bool = False, hold_tokens: bool = False,
           clock: Callable[[], float] = time.monotonic,
           on_start: Callable[[RecordingHeader], None] | None = None) -> PlaySummary:
    """Publish the recording at ``path`` on ``bus`` at ``speed`` x the recorded pace.

    Parameters
    ----------
    path
        The recording.
    bus
        Where to publish: each message is put on its recorded key; each
        recorded liveliness change declares (``alive``) or withdraws a token.
    stop
        Set it to stop (checked before every message; the waits between
        messages are ``stop.wait(delay)``).
    speed
        Recorded seconds per second; 0 publishes as fast as possible.
    loop
        Start again from the first line at the end, until ``stop`` (a pass
        that published nothing ends the loop).
    hold_tokens
        When the file ends (not when stopped, nor between passes of a loop),
        leave the tokens alive at the end of the recording declared: they go
        when ``bus`` closes, so a dashboard keeps showing the last state.
    clock
        The monotonic clock the pace is kept on (injected for tests, with a
        ``stop`` whose ``wait`` advances it).
    on_start
        Called with the header once it has been read, before anything is published.

    Returns
    -------
    PlaySummary

    Raises
    ------
    RecordingError
        A file that cannot be read or is not a recording (before anything
        is published); a garbage line (when it is reached: what came before
        was published).
    ValueError
        A key the bus refuses.

    Notes
    -----
    Message ``i`` of a pass is due ``(t_i - t_0) / speed`` after the pass
    started (``t_0``: the first line's ``t``, so the silence before it is
    skipped); the schedule does not drift, and a message that is late is
    published at once. The tokens a pass declared are withdrawn at its end
    (unless ``hold_tokens``, see above).
    """
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"speed must be a number >= 0, got {speed}")
    name = os.fspath(path)
    started = clock()
    total, passes = _Pass(), 0
    while True:
        with open_recording(path) as rec:
            if passes == 0 and on_start is not None:
                on_start(rec.header)
            one = _play_pass(rec, bus, stop, speed, clock, hold=hold_tokens and not loop)
        passes += 1
        total.messages += one.messages
        total.alive += one.alive
        total.span_s, total.truncated, total.lines = one.span_s, one.truncated, one.lines
        if one.stopped or not loop or not (one.messages or one.alive) or stop.is_set():
            total.stopped = one.stopped or stop.is_set()
            break
    return PlaySummary(path=name, messages=total.messages, alive=total.alive, passes=passes,
                       span_s=total.span_s, elapsed_s=clock() - started, speed=speed,
                       truncated=total.truncated, lines=total.lines, stopped=total.stopped)


def _play_pass(rec: Recording, bus: Bus, stop: threading.Event, speed: float,
               clock: Callable[[], float], *, hold: bool = False) -> _Pass:
    """One pass over ``rec``: publish on schedule; withdraw its tokens at the end.

    ``hold``: a pass that reached the end of the file leaves its tokens to the bus.
    """
    result = _Pass()
    tokens: dict[str, Closeable] = {}
    start = clock()
    first: float | None = None
    try:
        for r in rec.records():
            if first is None:
                first = r.t
            if speed > 0:
                delay = start + (r.t - first) / speed - clock()
                if delay > 0 and stop.wait(delay):
                    result.stopped = True
                    break
            if stop.is_set():
                result.stopped = True
                break
            _publish(bus, r, tokens)
            result.span_s = max(result.span_s, r.t - first)
            if r.payload is None:
                result.alive += 1
            else:
                result.messages += 1
        else:
            if hold:
                tokens.clear()  # the bus withdraws them when it closes
    finally:
        for token in tokens.values():
            token.close()
    result.truncated, result.lines = rec.truncated, rec.lines
    return result


def _publish(bus: Bus, r: Record, tokens: dict[str, Closeable]) -> None:
    if r.payload is not None:
        bus.put(r.key, r.payload)
    elif r.alive and r.key not in tokens:
        tokens[r.key] = bus.token(r.key)
    elif not r.alive and r.key in tokens:
        tokens.pop(r.key).close()
