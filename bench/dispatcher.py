"""Dispatcher benchmark: the service over real Zenoh on loopback, beside planning alone.

    .venv/bin/python -m bench.dispatcher [--quick] [--reps N] [--out bench/results]

``pitdispatch serve --listen tcp/127.0.0.1:<free port> --workers N`` runs as a
subprocess (its embedded router listens on loopback only, multicast scouting
off); this process is the load generator, a raw Zenoh client session that
connects to that endpoint and sends :class:`~dispatcher.protocol.RouteRequest`
queries on ``mine/{site}/plan`` (``session.get`` with a FIFO handler per
query: one at a time, or a sliding window of outstanding gets). With
``--workers 0`` (the default: planning threads in the server process), then ``1``
and ``2`` (worker processes, the crash-isolation option), in one run, on the
built-in ``demo`` site:

1. latency added by the service: the same seeded requests (random reachable
   cells, every start and goal cell used once, so nothing is cached) planned
   with ``planner.plan()`` in this process, then sent through the service,
   interleaved request by request;
2. the sequential floor: an error reply (no planning) and a cache hit;
3. planning-bound throughput: unique requests, 64 in flight;
4. cached-reply throughput: 64 routes planned once, then requests for them,
   128 in flight;
5. memory (PSS/USS from ``/proc/<pid>/smaps_rollup``) of the server and its
   worker processes if any, and the size of the shared-memory terrain block;
6. at ``--workers 0`` only (worker processes map the same fields, as
   tests/dispatcher/test_pool_fields.py shows, but are not timed here): field
   routes, ``algorithm="exact"`` from a fresh cell to a named location,
   answered from the server's distance fields: how long after ``serving`` the
   fields were ready, sequential latency, and throughput with 64 in flight;

and, for the worker-process counts, memory again on a 2000 x 2000 synthetic pit
(a site TOML with a ``[terrain.synthetic]`` table in a temporary directory)
after every worker planned at least one route. The issue's targets are judged
at the default (``--workers 0``); the worker-process rows are for comparison.
It writes ``dispatcher.md`` (quoted by the docs) and ``dispatcher.json`` (raw
numbers) into ``--out``.

``--quick`` (a smoke run: fewer requests, one repetition, the demo site only)
writes into ``bench/results/quick`` unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import glob
import importlib.metadata
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common
from bench._common import environment_section, fmt, fmt_ms, md_table, median

log = logging.getLogger("bench.dispatcher")

_BENCH_DIR = Path(__file__).resolve().parent
REPO = _BENCH_DIR.parent
SITE = "demo"
PREFIX = "mine"
SHM_DIR = "/dev/shm"
SHM_PREFIX = "pitdispatch_"

# Targets from the issue, on the 2-core machine, judged at serve's default --workers
# (ServiceSettings().workers: planning threads in the server process).
DEFAULT_WORKERS = 0
TARGET_ADDED_P50_MS = 1.0
TARGET_CACHED_RPS = 5000.0
CACHED_IN_FLIGHT = 128
PLAN_IN_FLIGHT = 64
CACHED_ROUTES = 64  # distinct routes the cached phase asks for, planned once before timing
# field routes (issue 12): exact routes with a named endpoint, read out of a distance field
TARGET_FIELD_P50_MS = 2.0
TARGET_FIELD_RPS = 1000.0
FIELD_IN_FLIGHT = PLAN_IN_FLIGHT
FIELD_WARMUP = 16  # field requests before the timed field phases (not counted)
FIELD_READY_POLLS = 400  # at most this many requests (fresh cells) wait for the fields
FIELD_READY_TIMEOUT_S = 60.0

GET_TIMEOUT_S = 10.0
START_TIMEOUT_S = 300.0  # the 2000² pit builds its terrain and move graph before serving
STOP_TIMEOUT_S = 60.0
PHASE_DEADLINE_S = 180.0  # no phase issues new requests past this
# (from, to, algorithm): astar, which finishes floor -> rim at 2000² within the default
# 2,000,000-expansion budget, and last one request with the site's defaults (improved)
PIT_REQUESTS: tuple[tuple[str, str, str | None], ...] = (
    ("shovel-1", "crusher", "astar"), ("shovel-2", "crusher", "astar"),
    ("shovel-3", "crusher", "astar"), ("shovel-1", "dump-1", "astar"),
    ("shovel-1", "crusher", None))
CLK_TCK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- statistics
def _pct(values: Sequence[float] | np.ndarray, q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else None


def _summary(values: Sequence[float]) -> dict[str, Any]:
    """p50 / p95 / p99 / mean / min / max of a list of milliseconds."""
    if not values:
        return {"n": 0, "p50": None, "p95": None, "p99": None, "mean": None, "min": None,
                "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "p50": _pct(a, 50), "p95": _pct(a, 95), "p99": _pct(a, 99),
            "mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}


# --------------------------------------------------------------------------- /proc
def _children(pid: int) -> list[int]:
    out: list[int] = []
    for path in glob.glob(f"/proc/{pid}/task/*/children"):
        with contextlib.suppress(OSError):
            out += [int(x) for x in Path(path).read_text().split()]
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(
            errors="replace").strip()
    except OSError:
        return ""


def _stat(pid: int) -> tuple[int, float] | None:
    """``(ppid, cpu seconds)`` of ``pid`` from ``/proc/<pid>/stat``; None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text[text.rindex(")") + 2:].split()  # the fields after "(comm)"
    return int(rest[1]), (int(rest[11]) + int(rest[12])) / CLK_TCK


def process_tree(root: int) -> list[dict[str, Any]]:
    """``root`` and its descendants, each with a role: server, forkserver, resource tracker,
    worker (a child of the forkserver) or other."""
    procs: list[dict[str, Any]] = []
    todo: list[tuple[int, int | None]] = [(root, None)]
    forkservers: set[int] = set()
    while todo and len(procs) < 64:  # bounded
        pid, parent = todo.pop(0)
        cmd = _cmdline(pid)
        if pid == root:
            role = "server"
        elif "resource_tracker" in cmd:
            role = "resource tracker"
        elif "forkserver" in cmd and parent == root:
            role = "forkserver"
            forkservers.add(pid)
        elif parent in forkservers:
            role = "worker"
        else:
            role = "other"
        procs.append({"pid": pid, "ppid": parent, "role": role})
        todo += [(c, pid) for c in _children(pid)]
    return procs


def cpu_times(root: int) -> dict[int, float]:
    """CPU seconds (user + system) of every process of the tree, by pid."""
    out = {}
    for p in process_tree(root):
        st = _stat(p["pid"])
        if st is not None:
            out[p["pid"]] = st[1]
    return out


def thread_times(pid: int) -> dict[int, tuple[str, float]]:
    """``tid -> (thread name, CPU seconds)`` for every thread of ``pid``."""
    out = {}
    for path in glob.glob(f"/proc/{pid}/task/*/stat"):
        try:
            text = Path(path).read_text()
        except OSError:
            continue
        comm = text[text.index("(") + 1:text.rindex(")")]
        rest = text[text.rindex(")") + 2:].split()
        out[int(path.split("/")[4])] = (comm, (int(rest[11]) + int(rest[12])) / CLK_TCK)
    return out


def busiest_thread(before: dict[int, tuple[str, float]],
                   after: dict[int, tuple[str, float]]) -> dict[str, Any]:
    best: dict[str, Any] = {"name": None, "cpu_s": 0.0}
    for tid, (name, t) in after.items():
        d = t - before.get(tid, (name, 0.0))[1]
        if d > best["cpu_s"]:
            best = {"name": name, "tid": tid, "cpu_s": d}
    return best


def host_busy_cpu() -> float:
    """CPU seconds the whole host spent busy (user, nice, system, irq, softirq) so far."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq = (int(x) for x in fields[:7])
    return (user + nice + system + irq + softirq) / CLK_TCK


def _self_cpu() -> float:
    t = os.times()
    return t.user + t.system


def _rollup(pid: int) -> dict[str, int]:
    """``/proc/<pid>/smaps_rollup`` in bytes (Rss, Pss, Private_*, Pss_Shmem, ...)."""
    out: dict[str, int] = {}
    try:
        lines = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
    except OSError:
        return out
    for line in lines[1:]:
        parts = line.split()
        if len(parts) >= 3 and parts[2] == "kB":
            out[parts[0].rstrip(":")] = int(parts[1]) * 1024
    return out


def _terrain_maps(pid: int) -> dict[str, int]:
    """Rss, Pss and private bytes of the mappings of ``/dev/shm/pitdispatch_*`` in ``pid``.

    A shared-memory page mapped by one process only is *private* to it (counted in its
    USS): with one worker, the terrain pages it touched show up in its USS.
    """
    rss = pss = private = 0
    inside = False
    try:
        lines = Path(f"/proc/{pid}/smaps").read_text().splitlines()
    except OSError:
        return {"rss": 0, "pss": 0, "private": 0}
    for line in lines:
        head = line.split(maxsplit=5)
        if head and "-" in head[0] and not head[0].endswith(":"):
            inside = len(head) >= 6 and f"{SHM_DIR}/{SHM_PREFIX}" in head[5]
        elif inside and head[0] == "Rss:":
            rss += int(head[1]) * 1024
        elif inside and head[0] == "Pss:":
            pss += int(head[1]) * 1024
        elif inside and head[0] in ("Private_Clean:", "Private_Dirty:"):
            private += int(head[1]) * 1024
    return {"rss": rss, "pss": pss, "private": private}


def shm_blocks(server_pid: int) -> list[dict[str, Any]]:
    """The terrain blocks the server created: name, size, bytes allocated in tmpfs."""
    out = []
    for path in sorted(glob.glob(f"{SHM_DIR}/{SHM_PREFIX}{server_pid}_*")):
        with contextlib.suppress(OSError):
            st = os.stat(path)
            out.append({"name": os.path.basename(path), "size": st.st_size,
                        "allocated": st.st_blocks * 512})
    return out


def memory_snapshot(server_pid: int) -> dict[str, Any]:
    """PSS/USS of every process of the server's tree, the terrain mappings, the shm block."""
    procs = []
    for p in process_tree(server_pid):
        r = _rollup(p["pid"])
        if not r:
            continue
        tm = _terrain_maps(p["pid"])
        st = _stat(p["pid"])
        procs.append({**p, "rss": r.get("Rss", 0), "pss": r.get("Pss", 0),
                      "uss": r.get("Private_Clean", 0) + r.get("Private_Dirty", 0),
                      "pss_shmem": r.get("Pss_Shmem", 0), "terrain_rss": tm["rss"],
                      "terrain_pss": tm["pss"], "terrain_private": tm["private"],
                      "cpu_s": st[1] if st else None})
        procs[-1]["uss_excl_terrain"] = procs[-1]["uss"] - tm["private"]
    blocks = shm_blocks(server_pid)
    sum_pss = sum(p["pss"] for p in procs)
    sum_terrain = sum(p["terrain_pss"] for p in procs)
    block = sum(b["allocated"] for b in blocks)
    workers = [p for p in procs if p["role"] == "worker"]
    return {"processes": procs, "blocks": blocks, "sum_pss": sum_pss,
            "sum_terrain_pss": sum_terrain, "block_bytes": sum(b["size"] for b in blocks),
            "block_allocated": block,
            # the terrain counted exactly once: its mapped share replaced by the whole block
            "host_total": sum_pss - sum_terrain + block,
            "workers": len(workers),
            "server_pss": sum(p["pss"] for p in procs if p["role"] == "server"),
            "worker_pss": [p["pss"] for p in workers], "worker_uss": [p["uss"] for p in workers],
            "worker_uss_excl_terrain": [p["uss_excl_terrain"] for p in workers],
            "worker_terrain_rss": [p["terrain_rss"] for p in workers],
            "worker_terrain_pss": [p["terrain_pss"] for p in workers]}


# --------------------------------------------------------------------------- the server
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve_cmd() -> list[str]:
    script = Path(sys.executable).with_name("pitdispatch")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "dispatcher.cli"]


class Server:
    """``pitdispatch serve`` as a subprocess: started, waited for, stopped with SIGINT."""

    def __init__(self, site: str, workers: int, log_dir: Path) -> None:
        self.site, self.workers = site, workers
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_path = log_dir / f"serve_{Path(site).stem}_w{workers}_{self.port}.log"
        self.cmd = [*_serve_cmd(), "serve", "--site", site, "--listen", self.endpoint,
                    "--workers", str(workers),
                    "--data-dir", str(self.log_path.with_suffix(".data"))]  # a fresh store
        self.proc: subprocess.Popen[str] | None = None
        self.banner = ""
        self.startup_s = math.nan
        self.serving_t = math.nan  # perf_counter() when the `serving` line was read
        self.exit_code: int | None = None
        self.stop_s = math.nan
        self.shm_left: list[str] = []

    def start(self) -> Server:
        log.info("   starting: %s", " ".join(self.cmd[-9:-2]))
        err = self.log_path.open("w")
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=err,
                                     stdin=subprocess.DEVNULL, text=True)
        err.close()
        lines: list[str] = []
        seen = threading.Event()

        def read() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:  # ends at EOF, when the server exits
                lines.append(line.rstrip())
                if "serving" in line and not seen.is_set():
                    self.serving_t = time.perf_counter()
                    seen.set()

        threading.Thread(target=read, daemon=True, name="serve-stdout").start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not seen.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                tail = self.log_path.read_text()[-2000:]
                raise RuntimeError(f"server did not start ({' '.join(self.cmd)}): "
                                   f"exit {self.proc.returncode}, stdout {lines[-5:]}, "
                                   f"stderr ...{tail}")
        self.startup_s = time.perf_counter() - t0
        self.banner = next(line for line in lines if "serving" in line)
        log.info("   %s (%.1f s)", self.banner, self.startup_s)
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def stop(self) -> None:
        if self.proc is None or self.exit_code is not None:
            return
        t0 = time.perf_counter()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.exit_code = self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            log.warning("server pid %d did not stop in %.0f s: killing it", self.pid,
                        STOP_TIMEOUT_S)
            self.proc.kill()
            self.exit_code = self.proc.wait(10)
        self.stop_s = time.perf_counter() - t0
        self.shm_left = [b["name"] for b in shm_blocks(self.pid)]

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def summary(self) -> dict[str, Any]:
        return {"cmd": " ".join(self.cmd), "banner": self.banner, "startup_s": self.startup_s,
                "stop_s": self.stop_s, "exit_code": self.exit_code,
                "shm_left_after_stop": self.shm_left}


# --------------------------------------------------------------------------- the client
class Client:
    """A raw Zenoh client session on the server's endpoint (multicast scouting off)."""

    def __init__(self, endpoint: str, site: str) -> None:
        import zenoh

        from dispatcher.protocol import Keys
        from dispatcher.transport.zenoh_bus import client_config

        self._zenoh = zenoh
        self._fifo = zenoh.handlers.FifoChannel
        self._encoding = zenoh.Encoding.APPLICATION_JSON
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(client_config([endpoint]))))
        self.keys = Keys(PREFIX, site)
        self.key = self.keys.plan()
        self._metrics_sub: Any = None
        self.metrics: list[tuple[float, bytes]] = []  # (perf_counter, Metrics JSON), newest last

    def watch_metrics(self) -> None:
        """Keep the server's Metrics messages (published once a second) in :attr:`metrics`."""
        def on_sample(sample: Any) -> None:
            self.metrics.append((time.perf_counter(), sample.payload.to_bytes()))
            del self.metrics[:-8]

        self._metrics_sub = self.session.declare_subscriber(self.keys.metrics_all(), on_sample)

    def metrics_after(self, t: float, timeout: float = 3.0) -> dict[str, Any] | None:
        """The first Metrics message received after ``perf_counter()`` ``t`` (decoded), or None."""
        from dispatcher.protocol import Metrics, decode

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for at, data in list(self.metrics):
                if at > t:
                    return decode(Metrics, data).model_dump(mode="json")
            time.sleep(0.05)
        return None

    def issue(self, payload: bytes) -> Any:
        return self.session.get(self.key, self._fifo(4), payload=payload,
                                encoding=self._encoding, timeout=GET_TIMEOUT_S)

    @staticmethod
    def drain(handler: Any) -> tuple[str, bytes]:
        """``("ok" | "err" | "none", payload)`` of the first reply; waits for the final."""
        kind, data = "none", b""
        for r in handler:  # ends when the query is final (answered or timed out)
            if kind != "none":
                continue
            if r.ok is not None:
                kind, data = "ok", r.ok.payload.to_bytes()
            elif r.err is not None:
                kind, data = "err", r.err.payload.to_bytes()
        return kind, data

    def get(self, payload: bytes) -> tuple[str, bytes]:
        return self.drain(self.issue(payload))

    def timed_get(self, payload: bytes) -> tuple[str, bytes, float]:
        """:meth:`get`, and ms from issuing it to receiving the first reply (the answer;
        zenoh's final, which follows it, is still drained before returning)."""
        kind, data, t_reply = "none", b"", math.nan
        t0 = time.perf_counter()
        for r in self.issue(payload):
            if kind != "none":
                continue
            t_reply = time.perf_counter()
            if r.ok is not None:
                kind, data = "ok", r.ok.payload.to_bytes()
            elif r.err is not None:
                kind, data = "err", r.err.payload.to_bytes()
        if kind == "none":
            t_reply = time.perf_counter()
        return kind, data, (t_reply - t0) * 1e3

    def close(self) -> None:
        if self._metrics_sub is not None:
            self._metrics_sub.undeclare()
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def error_code(data: bytes, *, message: bool = False) -> str:
    """The wire error code of an error reply (with its message if asked)."""
    from dispatcher.protocol import Error, decode

    try:
        e = decode(Error, data)
    except Exception:
        return f"zenoh: {data[:60].decode(errors='replace')}"
    return f"{e.code.value}: {e.message}" if message else str(e.code.value)


def wait_ready(client: Client, payload: bytes, attempts: int = 50) -> None:
    """Until the server's queryable answers this client (bounded)."""
    for _ in range(attempts):
        kind, _ = client.get(payload)
        if kind in ("ok", "err"):
            return
        time.sleep(0.1)
    raise RuntimeError("the server's plan queryable never answered")


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


# --------------------------------------------------------------------------- requests
@dataclass
class Workload:
    """Seeded request pairs on the demo site: random reachable cells, each used once."""

    cells: list[tuple[int, int]]
    pos: int = 0
    names: dict[str, int] = field(default_factory=dict)

    @classmethod
    def make(cls, site: Any, seed: int) -> Workload:
        from planner import move_graph

        terrain = site.terrain
        graph = move_graph(terrain, site.profile("loaded").grade_limit, 8)
        main = int(graph.component[graph.index(*terrain.locations["crusher"])])
        rows, cols = terrain.shape
        comp = np.asarray(graph.component).reshape(rows + 2, cols + 2)[1:-1, 1:-1]
        rc = np.argwhere(comp == main)  # (row, col) of every cell connected to the crusher
        order = np.random.default_rng(seed).permutation(len(rc))
        return cls([(int(rc[i][1]), int(rc[i][0])) for i in order])

    def pairs(self, n: int, name: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
        """``n`` new pairs; no cell is ever handed out twice."""
        if self.pos + 2 * n > len(self.cells):
            raise ValueError(f"workload exhausted: {n} pairs asked, "
                             f"{(len(self.cells) - self.pos) // 2} left")
        chunk = self.cells[self.pos:self.pos + 2 * n]
        self.pos += 2 * n
        self.names[name] = n
        return list(zip(chunk[0::2], chunk[1::2], strict=True))

    def singles(self, n: int, name: str, skip: set[tuple[int, int]]) -> list[tuple[int, int]]:
        """``n`` new cells, none of them in ``skip`` (passed over, never handed out)."""
        out: list[tuple[int, int]] = []
        while len(out) < n:
            if self.pos >= len(self.cells):
                raise ValueError(f"workload exhausted: {n} cells asked for {name}")
            c = self.cells[self.pos]
            self.pos += 1
            if c not in skip:
                out.append(c)
        self.names[name] = n
        return out


def request_bytes(rid: str, start: Any, goal: Any, algorithm: str | None = None) -> bytes:
    from dispatcher.protocol import Point, RouteRequest, encode

    def point(p: Any) -> Any:
        return Point(location=p) if isinstance(p, str) else Point(cell=tuple(p))

    return encode(RouteRequest(request_id=rid, start=point(start), goal=point(goal),
                               algorithm=algorithm))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- phases
def run_window(client: Client, payloads: list[bytes], rids: list[str], window: int,
               *, expect_hit: bool | None, sample_every: int = 0,
               method: str | None = None, keep_samples: bool = False) -> dict[str, Any]:
    """Keep ``window`` gets outstanding (a FIFO handler each, drained oldest first).

    Latency runs from issuing a get to draining its reply, so it includes the
    wait behind older outstanding gets. Each reply is checked cheaply (its
    request id, the cache-hit flag, with ``method`` the Route's ``method``) while
    timing; a sample is decoded after (``keep_samples``: also returned, ``_samples``).
    """
    n = len(payloads)
    lat: list[float] = []
    errors: dict[str, int] = {}
    hits = misses = wrong_id = replies_bytes = method_ok = 0
    method_tag = f'"method":"{method}"'.encode() if method else b""
    samples: list[tuple[str, bytes]] = []
    outstanding: deque[tuple[int, float, Any]] = deque()
    deadline = time.monotonic() + PHASE_DEADLINE_S
    issued = 0
    with _gc_paused():
        t_start = time.perf_counter()
        while issued < n and len(outstanding) < window:
            outstanding.append((issued, time.perf_counter(), client.issue(payloads[issued])))
            issued += 1
        while outstanding:
            i, t0, h = outstanding.popleft()
            kind, data = client.drain(h)
            lat.append((time.perf_counter() - t0) * 1e3)
            if issued < n and time.monotonic() < deadline:
                outstanding.append((issued, time.perf_counter(), client.issue(payloads[issued])))
                issued += 1
            if kind == "ok":
                replies_bytes += len(data)
                if b'"cache_hit":true' in data:
                    hits += 1
                else:
                    misses += 1
                if f'"request_id":"{rids[i]}"'.encode() not in data:
                    wrong_id += 1
                if method_tag and method_tag in data:
                    method_ok += 1
                if sample_every and i % sample_every == 0:
                    samples.append((rids[i], data))
            else:
                code = error_code(data) if kind == "err" else "no reply"
                errors[code] = errors.get(code, 0) + 1
        elapsed = time.perf_counter() - t_start
    ok = n_ok = hits + misses
    bad_samples = 0
    if samples:
        from dispatcher.protocol import Route, decode

        for rid, data in samples:
            r = decode(Route, data)
            if r.request_id != rid or (expect_hit is not None and r.cache_hit != expect_hit):
                bad_samples += 1
    out: dict[str, Any] = {
        "requests": issued, "window": window, "elapsed_s": elapsed,
        "replies_per_s": issued / elapsed if elapsed > 0 else None,
        "ok": ok, "errors": errors, "n_errors": sum(errors.values()), "cache_hits": hits,
        "cache_misses": misses, "wrong_request_id": wrong_id,
        "mean_reply_bytes": replies_bytes / n_ok if n_ok else None,
        "decoded_samples": len(samples), "bad_samples": bad_samples,
        "stopped_early": issued < n, "latency_ms": _summary(lat), "_lat": lat}
    if method:
        out["method"], out["method_replies"] = method, method_ok
    if keep_samples:
        out["_samples"] = samples
    return out


def phase_latency(client: Client, site: Any, pairs: list[Any], tag: str) -> dict[str, Any]:
    """Each request planned alone here, then through the service (unique, so not cached)."""
    from dispatcher.protocol import Route, decode
    from planner import plan

    terrain, profile, options = site.terrain, site.profile("loaded"), site.planner.options()
    payloads = [request_bytes(f"{tag}-{i}", a, b) for i, (a, b) in enumerate(pairs)]
    rows: list[dict[str, Any]] = []
    with _gc_paused():
        for i, (a, b) in enumerate(pairs):
            t0 = time.perf_counter()
            alone = plan(terrain, a, b, profile, options)
            alone_ms = (time.perf_counter() - t0) * 1e3
            kind, data, e2e_ms = client.timed_get(payloads[i])
            row: dict[str, Any] = {"start": list(a), "goal": list(b), "alone_ms": alone_ms,
                                   "alone_plan_ms": alone.plan_ms, "e2e_ms": e2e_ms,
                                   "alone_cost": alone.cost, "kind": kind}
            rows.append(row)
            row["_data"] = data
    for i, row in enumerate(rows):  # decoded after the timing
        data = row.pop("_data")
        if row["kind"] != "ok":
            row["error"] = error_code(data) if row["kind"] == "err" else "no reply"
            continue
        r = decode(Route, data)
        row.update(plan_ms=r.plan_ms, cache_hit=r.cache_hit, cost=r.cost,
                   request_id_ok=r.request_id == f"{tag}-{i}",
                   terrain_version=r.terrain_version, waypoints=len(r.waypoints),
                   reply_bytes=len(data))
        row["added_reply_ms"] = row["e2e_ms"] - r.plan_ms
        row["added_alone_ms"] = row["e2e_ms"] - row["alone_ms"]
    ok = [r for r in rows if r["kind"] == "ok"]
    versions = sorted({r["terrain_version"] for r in ok})
    return {
        "requests": len(rows), "ok": len(ok), "errors": len(rows) - len(ok),
        "cache_hits": sum(bool(r["cache_hit"]) for r in ok),
        "wrong_request_id": sum(not r["request_id_ok"] for r in ok),
        "cost_mismatch": sum(abs(r["cost"] - r["alone_cost"]) > 1e-9 * max(1.0, r["cost"])
                             for r in ok),
        "terrain_versions": versions, "local_terrain_version": terrain.version,
        "e2e_ms": _summary([r["e2e_ms"] for r in ok]),
        "plan_ms_reply": _summary([r["plan_ms"] for r in ok]),
        "alone_ms": _summary([r["alone_ms"] for r in ok]),
        "added_reply_ms": _summary([r["added_reply_ms"] for r in ok]),
        "added_alone_ms": _summary([r["added_alone_ms"] for r in ok]),
        "mean_waypoints": float(np.mean([r["waypoints"] for r in ok])) if ok else None,
        "mean_reply_bytes": float(np.mean([r["reply_bytes"] for r in ok])) if ok else None,
        "rows": rows}


def phase_sequential(client: Client, payloads: list[bytes]) -> dict[str, Any]:
    """One request at a time: e2e per request and what came back."""
    lat: list[float] = []
    kinds: dict[str, int] = {}
    hits = 0
    with _gc_paused():
        for p in payloads:
            kind, data, ms = client.timed_get(p)
            lat.append(ms)
            key = kind if kind != "err" else f"err {error_code(data)}"
            kinds[key] = kinds.get(key, 0) + 1
            hits += kind == "ok" and b'"cache_hit":true' in data
    return {"requests": len(payloads), "replies": kinds, "cache_hits": hits,
            "e2e_ms": _summary(lat)}


def phase_pool_hop(workers: int, site: Any, pairs: list[Any]) -> dict[str, Any]:
    """The planner pool alone, in this process, no Zenoh: ``submit`` → ``done``.

    The service's pool for ``workers``: for 0 (the default) a ``ThreadPool`` with a
    thread per core, else a ``ProcessPool`` of that many worker processes.

    One job at a time; ``hop`` = submit → done − the result's ``plan_ms``. ``done`` is
    where the service answers: its outcome carries the encoded planned part
    (``planned_json``). For a ``ThreadPool`` the hop is the hand-off to a planning
    thread and the encoding there; for a ``ProcessPool``, pickling the job, a pipe each
    way (the worker sends one message with the result), and unpickling and encoding on
    the results thread.
    """
    from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome, ProcessPool, ThreadPool

    terrain, profile, options = site.terrain, site.profile("loaded"), site.planner.options()
    pool: PlannerPool = (
        ProcessPool(terrain, workers=workers, grade_limits=(profile.grade_limit,)) if workers
        else ThreadPool(terrain, workers=os.cpu_count() or 1,
                        grade_limits=(profile.grade_limit,)))
    hop: list[float] = []
    queued: list[float] = []
    failed = 0
    try:
        for i, (a, b) in enumerate(pairs):
            box: dict[str, Any] = {}
            ev = threading.Event()

            def done(o: PlanOutcome, box: dict[str, Any] = box, ev: threading.Event = ev) -> None:
                box["t"], box["o"] = time.perf_counter(), o
                ev.set()

            t0 = time.perf_counter()
            pool.submit(PlanJob(i, terrain.version, a, b, profile, options), done)
            if not ev.wait(GET_TIMEOUT_S) or box["o"].result is None:
                failed += 1
                continue
            if i < 8:  # each worker's first jobs: warm-up
                continue
            o = box["o"]
            hop.append((box["t"] - t0) * 1e3 - o.result.plan_ms)
            queued.append(o.queued_ms)
    finally:
        pool.close()
    return {"pool": type(pool).__name__, "requests": len(pairs), "failed": failed,
            "hop_ms": _summary(hop), "queued_ms": _summary(queued)}


def _cpu_delta(before: dict[int, float], after: dict[int, float],
               tree: list[dict[str, Any]]) -> dict[str, Any]:
    roles = {p["pid"]: p["role"] for p in tree}
    out: dict[str, Any] = {"server": 0.0, "helpers": 0.0, "workers": []}
    for pid, t in after.items():
        d = t - before.get(pid, 0.0)
        role = roles.get(pid, "other")
        if role == "server":
            out["server"] += d
        elif role == "worker":
            out["workers"].append(d)
        else:
            out["helpers"] += d
    return out


def phase_throughput(client: Client, server: Server, pairs_per_rep: list[list[Any]],
                     window: int, tag: str, *, expect_hit: bool, algorithm: str | None = None,
                     method: str | None = None) -> dict[str, Any]:
    """``len(pairs_per_rep)`` timed runs, ``window`` requests in flight.

    With ``method``, replies are counted by it while timing and the decoded samples
    are returned too (``_samples``: ``(pair, request id, reply)``, for the caller).
    """
    runs = []
    lat_all: list[float] = []
    kept: list[tuple[Any, str, bytes]] = []
    for rep, pairs in enumerate(pairs_per_rep):
        rids = [f"{tag}-r{rep}-{i}" for i in range(len(pairs))]
        payloads = [request_bytes(rid, a, b, algorithm)
                    for rid, (a, b) in zip(rids, pairs, strict=True)]
        tree = process_tree(server.pid)
        before, self0, load0 = cpu_times(server.pid), _self_cpu(), os.getloadavg()[0]
        threads0, host0 = thread_times(server.pid), host_busy_cpu()
        r = run_window(client, payloads, rids, window, expect_hit=expect_hit,
                       sample_every=max(1, len(payloads) // 50), method=method,
                       keep_samples=method is not None)
        by_rid = dict(zip(rids, pairs, strict=True))
        kept += [(by_rid[rid], rid, data) for rid, data in r.pop("_samples", [])]
        host = host_busy_cpu() - host0
        cpu = _cpu_delta(before, cpu_times(server.pid), tree)
        cpu["load_generator"] = _self_cpu() - self0
        cpu["other_jobs"] = max(0.0, host - cpu["load_generator"] - cpu["server"]
                                - cpu["helpers"] - sum(cpu["workers"]))
        cpu["server_busiest_thread"] = busiest_thread(threads0, thread_times(server.pid))
        r["cpu_s"] = cpu
        r["loadavg_1m_before"] = round(load0, 2)
        lat_all += r.pop("_lat")
        runs.append(r)
        log.info("      run %d: %d requests, %.0f/s, p50 %.2f ms, p99 %.2f ms, errors %d, "
                 "hits %d", rep + 1, r["requests"], r["replies_per_s"] or 0,
                 r["latency_ms"]["p50"] or math.nan, r["latency_ms"]["p99"] or math.nan,
                 r["n_errors"], r["cache_hits"])
    rps = [r["replies_per_s"] for r in runs if r["replies_per_s"]]
    extra: dict[str, Any] = {}
    if method is not None:
        extra = {"method": method, "_samples": kept,
                 "method_replies": sum(r["method_replies"] for r in runs)}
    return {**extra, "window": window, "runs": runs, "requests": sum(r["requests"] for r in runs),
            "replies_per_s": median(rps), "replies_per_s_min": min(rps, default=None),
            "replies_per_s_max": max(rps, default=None), "latency_ms": _summary(lat_all),
            "errors": sum(r["n_errors"] for r in runs),
            "error_codes": _merge([r["errors"] for r in runs]),
            "cache_hits": sum(r["cache_hits"] for r in runs),
            "cache_misses": sum(r["cache_misses"] for r in runs),
            "wrong_request_id": sum(r["wrong_request_id"] for r in runs),
            "bad_samples": sum(r["bad_samples"] for r in runs),
            "stopped_early": any(r["stopped_early"] for r in runs),
            "mean_reply_bytes": median(r["mean_reply_bytes"] for r in runs
                                       if r["mean_reply_bytes"]),
            "cpu_s": {"server": sum(r["cpu_s"]["server"] for r in runs),
                      "helpers": sum(r["cpu_s"]["helpers"] for r in runs),
                      "workers": [sum(w) for w in zip(*(r["cpu_s"]["workers"] for r in runs),
                                                     strict=False)],
                      "load_generator": sum(r["cpu_s"]["load_generator"] for r in runs),
                      "other_jobs": sum(r["cpu_s"]["other_jobs"] for r in runs),
                      "server_busiest_thread": sum(r["cpu_s"]["server_busiest_thread"]["cpu_s"]
                                                   for r in runs),
                      "server_busiest_thread_name": runs[0]["cpu_s"]["server_busiest_thread"]
                      ["name"] if runs else None},
            "elapsed_s": sum(r["elapsed_s"] for r in runs)}


def _merge(dicts: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


# --------------------------------------------------------------------------- field routes
def _server_log_lines(server: Server, needle: str) -> list[str]:
    try:
        return [line for line in server.log_path.read_text().splitlines() if needle in line]
    except OSError:
        return []


def wait_fields(client: Client, server: Server, site: Any, cells: list[tuple[int, int]],
                tag: str) -> dict[str, Any]:
    """Until every named location's field answers: ``exact`` requests from fresh cells.

    Round-robin over the locations not yet answered by a field (one request each a
    round, 20 ms apart), bounded by ``len(cells)`` requests and FIELD_READY_TIMEOUT_S;
    raises with the server log otherwise. The time is from the `serving` line to the
    reply that completed the set.
    """
    names = sorted(site.terrain.locations)
    first: dict[str, float] = {}
    polls: list[dict[str, Any]] = []
    it = iter(cells)
    t_begin = time.perf_counter()
    deadline = time.monotonic() + FIELD_READY_TIMEOUT_S
    while len(first) < len(names):
        for name in [n for n in names if n not in first]:
            cell = next(it, None)
            if cell is None or time.monotonic() > deadline:
                tail = server.log_path.read_text()[-3000:]
                raise RuntimeError(
                    f"the server's fields were not ready after {len(polls)} requests and "
                    f"{time.perf_counter() - t_begin:.1f} s: fields answered {sorted(first)} "
                    f"of {names}; last replies {polls[-3:]}; server log ...{tail}")
            kind, data, ms = client.timed_get(
                request_bytes(f"{tag}-{len(polls)}", cell, name, "exact"))
            method = None
            if kind == "ok":
                method = "field" if b'"method":"field"' in data else (
                    "search" if b'"method":"search"' in data else "other")
            polls.append({"to": name, "kind": kind, "method": method, "e2e_ms": round(ms, 3),
                          **({"error": error_code(data, message=True)} if kind == "err" else {})})
            if method == "field":
                first[name] = time.perf_counter()
        if len(first) < len(names):
            time.sleep(0.02)
    t_ready = max(first.values())
    metrics = client.metrics_after(t_ready)
    return {"polls": len(polls), "poll_methods": _merge([{str(p["method"] or p["kind"]): 1}
                                                         for p in polls]),
            "first_replies": polls[:3],
            "ready_after_serving_s": t_ready - server.serving_t,
            "first_field_after_serving_s": {n: t - server.serving_t for n, t in first.items()},
            "waited_s": t_ready - t_begin, "serving_to_first_poll_s": t_begin - server.serving_t,
            "metrics_after_ready": None if metrics is None else {
                k: metrics.get(k) for k in ("fields_ready", "fields_pending", "field_mb",
                                            "plans", "uptime_s")},
            "server_log": _server_log_lines(server, "field")[-12:]}


def field_requests(cells: list[tuple[int, int]], names: list[str]) -> list[tuple[Any, str]]:
    """``(cell, location)``: each fresh cell to a named location, taken round-robin."""
    return [(c, names[i % len(names)]) for i, c in enumerate(cells)]


def _exact_cost(site: Any, start: Any, goal: Any) -> float:
    """The independent oracle: ``planner.plan(..., PlanOptions(algorithm="exact"))`` here."""
    from planner import PlanOptions, plan

    return float(plan(site.terrain, start, goal, site.profile("loaded"),
                      PlanOptions(algorithm="exact")).cost)


def _cost_differs(a: float, b: float) -> bool:
    return not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def phase_field_latency(client: Client, site: Any, reqs: list[tuple[Any, str]],
                        tag: str) -> dict[str, Any]:
    """Field routes one at a time through the service (each start cell fresh: uncached).

    After the timing: every reply decoded and checked (method, cache flag, request
    id, cost against the exact search in this process), and the server's pieces
    timed here on the same requests with this process's own fields: ``answer()``
    (the read-out), ``planned_part()`` (the encoding in the pool thread) and
    ``route_json()`` (the reply's splice).
    """
    from datetime import UTC, datetime

    from dispatcher.protocol import Route, decode
    from dispatcher.protocol.route_body import planned_part, route_json
    from planner.answer import answer
    from planner.fields import FieldSet, build_fields

    payloads = [request_bytes(f"{tag}-{i}", a, b, "exact") for i, (a, b) in enumerate(reqs)]
    rows: list[dict[str, Any]] = []
    with _gc_paused():
        for i, p in enumerate(payloads):
            kind, data, e2e_ms = client.timed_get(p)
            rows.append({"start": list(reqs[i][0]), "goal": reqs[i][1], "kind": kind,
                         "e2e_ms": e2e_ms, "_data": data})
    for i, row in enumerate(rows):  # decoded and checked after the timing
        data = row.pop("_data")
        if row["kind"] != "ok":
            row["error"] = error_code(data) if row["kind"] == "err" else "no reply"
            continue
        r = decode(Route, data)
        row.update(method=r.method, cache_hit=r.cache_hit, cost=r.cost, plan_ms=r.plan_ms,
                   nodes_expanded=r.nodes_expanded, request_id_ok=r.request_id == f"{tag}-{i}",
                   waypoints=len(r.waypoints), reply_bytes=len(data),
                   oracle_cost=_exact_cost(site, tuple(row["start"]), row["goal"]))
        row["added_reply_ms"] = row["e2e_ms"] - r.plan_ms
    # the server's pieces, in this process (its own FieldSet: nothing else here sees it)
    terrain, profile = site.terrain, site.profile("loaded")
    options = site.planner.options(algorithm="exact")
    fs = FieldSet(terrain.version)
    build = build_fields(terrain, sorted(terrain.locations), [profile], into=fs, threads=1)
    pieces: dict[str, list[float]] = {"answer": [], "planned_part": [], "route_json": []}
    stamp = datetime.now(UTC)
    with _gc_paused():
        for i, (a, b) in enumerate(reqs):
            t0 = time.perf_counter()
            res = answer(terrain, a, b, profile, options, fields=fs)
            t1 = time.perf_counter()
            planned = planned_part(res)
            t2 = time.perf_counter()
            route_json(sender="bench", seq=i, stamp=stamp, route_id=f"rq-{tag}-{i}", revision=1,
                       request_id=f"{tag}-{i}", terrain_version=terrain.version,
                       planned=planned, cache_hit=False)
            t3 = time.perf_counter()
            pieces["answer"].append((t1 - t0) * 1e3)
            pieces["planned_part"].append((t2 - t1) * 1e3)
            pieces["route_json"].append((t3 - t2) * 1e3)
    ok = [r for r in rows if r["kind"] == "ok"]
    errors = _merge([{r["error"]: 1} for r in rows if r["kind"] != "ok"])
    return {
        "requests": len(rows), "ok": len(ok), "errors": len(rows) - len(ok),
        "error_codes": errors,
        "method_field": sum(r["method"] == "field" for r in ok),
        "methods": _merge([{r["method"]: 1} for r in ok]),
        "cache_hits": sum(bool(r["cache_hit"]) for r in ok),
        "nonzero_expanded": sum(r["nodes_expanded"] != 0 for r in ok),
        "wrong_request_id": sum(not r["request_id_ok"] for r in ok),
        "cost_mismatch": sum(_cost_differs(r["cost"], r["oracle_cost"]) for r in ok),
        "e2e_ms": _summary([r["e2e_ms"] for r in ok]),
        "plan_ms_reply": _summary([r["plan_ms"] for r in ok]),
        "added_reply_ms": _summary([r["added_reply_ms"] for r in ok]),
        "mean_waypoints": float(np.mean([r["waypoints"] for r in ok])) if ok else None,
        "mean_reply_bytes": float(np.mean([r["reply_bytes"] for r in ok])) if ok else None,
        "here_ms": {k: _summary(v) for k, v in pieces.items()},
        "here_fields_built": len(build.built), "here_fields_build_ms": build.wall_ms,
        "rows": rows}


def phase_field_throughput(client: Client, server: Server, site: Any,
                           reqs_per_rep: list[list[tuple[Any, str]]],
                           tag: str) -> dict[str, Any]:
    """Distinct field routes, FIELD_IN_FLIGHT in flight; the decoded samples' costs checked."""
    from dispatcher.protocol import Route, decode

    t = phase_throughput(client, server, reqs_per_rep, FIELD_IN_FLIGHT, tag, expect_hit=False,
                         algorithm="exact", method="field")
    bad = {"method": 0, "cache_hit": 0, "request_id": 0, "nodes_expanded": 0, "cost": 0}
    samples = t.pop("_samples")
    for (a, b), rid, data in samples:
        r = decode(Route, data)
        bad["method"] += r.method != "field"
        bad["cache_hit"] += r.cache_hit
        bad["request_id"] += r.request_id != rid
        bad["nodes_expanded"] += r.nodes_expanded != 0
        bad["cost"] += _cost_differs(r.cost, _exact_cost(site, a, b))
    t["sample_checks"] = {"decoded": len(samples), "failing": bad}
    return t


# --------------------------------------------------------------------------- one server
def plan_once(client: Client, pairs: list[Any], tag: str) -> dict[str, Any]:
    """Each pair planned once through the service, 8 in flight (warm-up, cache priming)."""
    rids = [f"{tag}-{i}" for i in range(len(pairs))]
    r = run_window(client, [request_bytes(rid, a, b) for rid, (a, b) in zip(rids, pairs,
                                                                             strict=True)],
                   rids, 8, expect_hit=False)
    return {k: r[k] for k in ("requests", "ok", "n_errors", "cache_hits")}


def bench_demo(workers: int, args: argparse.Namespace, site: Any, plan_sets: dict[str, Any],
               log_dir: Path) -> dict[str, Any]:
    log.info("== demo site, --workers %d", workers)
    out: dict[str, Any] = {"workers": workers}
    log.info("   planner pool alone (in this process, no Zenoh)")
    out["pool_hop"] = phase_pool_hop(workers, site, plan_sets["latency"])
    log.info("      hop p50 %.3f ms", out["pool_hop"]["hop_ms"]["p50"] or math.nan)
    fields = workers == 0 and "field_ready" in plan_sets  # timed at the default pool only
    with Server(SITE, workers, log_dir) as server, Client(server.endpoint, SITE) as client:
        if fields:
            client.watch_metrics()
        wait_ready(client, request_bytes(f"ready-w{workers}", "nowhere", "crusher"))
        if fields:  # before the other phases: the build is over before they start
            log.info("   waiting for the distance fields")
            out["fields_ready"] = fr = wait_fields(client, server, site,
                                                   plan_sets["field_ready"], f"fready-w{workers}")
            log.info("      fields ready %.2f s after `serving` (%d requests), metrics %s",
                     fr["ready_after_serving_s"], fr["polls"], fr["metrics_after_ready"])
        log.info("   warm-up")
        out["warmup"] = plan_once(client, plan_sets["warm"], f"warm-w{workers}")

        log.info("   latency: %d requests, plan() alone then the service, interleaved",
                 len(plan_sets["latency"]))
        out["latency"] = phase_latency(client, site, plan_sets["latency"], f"lat-w{workers}")
        lt = out["latency"]
        log.info("      e2e p50 %.2f ms, added vs reply plan_ms p50 %.2f / p99 %.2f ms, "
                 "cache hits %d", lt["e2e_ms"]["p50"], lt["added_reply_ms"]["p50"],
                 lt["added_reply_ms"]["p99"], lt["cache_hits"])

        log.info("   sequential floor: error reply and cache hit")
        n_floor = args.floor_requests
        out["floor_error"] = phase_sequential(
            client, [request_bytes(f"bad-w{workers}-{i}", "nowhere", "crusher")
                     for i in range(n_floor)])
        hit_pairs = plan_sets["latency"][:n_floor]
        out["floor_hit"] = phase_sequential(
            client, [request_bytes(f"hit-w{workers}-{i}", a, b)
                     for i, (a, b) in enumerate(hit_pairs)])

        log.info("   planning-bound throughput: %d x %d unique requests, %d in flight",
                 len(plan_sets["planning"]), len(plan_sets["planning"][0]), PLAN_IN_FLIGHT)
        out["planning"] = phase_throughput(client, server, plan_sets["planning"],
                                           PLAN_IN_FLIGHT, f"pb-w{workers}", expect_hit=False)

        log.info("   cached-reply throughput: %d routes, %d x %d requests, %d in flight",
                 len(plan_sets["cached"]), args.reps, args.cached_requests, CACHED_IN_FLIGHT)
        cached = plan_sets["cached"]
        out["cache_prime"] = plan_once(client, cached, f"prime-w{workers}")
        reps = [[cached[i % len(cached)] for i in range(args.cached_requests)]
                for _ in range(args.reps)]
        out["cached"] = phase_throughput(client, server, reps, CACHED_IN_FLIGHT,
                                         f"ch-w{workers}", expect_hit=True)

        out["memory"] = memory_snapshot(server.pid)
        if fields:  # after the memory snapshot: its routes would fill the route cache first
            names = sorted(site.terrain.locations)
            log.info("   field routes: warm-up, %d sequential", len(plan_sets["field_latency"]))
            out["field_warmup"] = phase_sequential(client, [
                request_bytes(f"fwarm-w{workers}-{i}", a, b, "exact") for i, (a, b) in
                enumerate(field_requests(plan_sets["field_warm"], names))])
            out["field_latency"] = fl = phase_field_latency(
                client, site, field_requests(plan_sets["field_latency"], names),
                f"flat-w{workers}")
            log.info("      e2e p50 %.3f / p95 %.3f / p99 %.3f ms, plan_ms p50 %.3f, method "
                     "field %d/%d, cache hits %d, cost mismatches %d", fl["e2e_ms"]["p50"],
                     fl["e2e_ms"]["p95"], fl["e2e_ms"]["p99"], fl["plan_ms_reply"]["p50"],
                     fl["method_field"], fl["requests"], fl["cache_hits"], fl["cost_mismatch"])
            log.info("   field-route throughput: %d x %d distinct requests, %d in flight",
                     len(plan_sets["field_tput"]), len(plan_sets["field_tput"][0]),
                     FIELD_IN_FLIGHT)
            out["field_tput"] = ft = phase_field_throughput(
                client, server, site,
                [field_requests(cells, names) for cells in plan_sets["field_tput"]],
                f"ft-w{workers}")
            log.info("      median %.0f/s, field replies %d/%d, sample checks %s",
                     ft["replies_per_s"], ft["method_replies"], ft["requests"],
                     ft["sample_checks"])
            out["field_metrics_end"] = client.metrics_after(time.perf_counter())
        out["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    out["server"] = server.summary()
    return out


def pit_site_file(tmp: Path, size: int, cell: float, seed: int) -> Path:
    path = tmp / f"pit{size}.toml"
    path.write_text(textwrap.dedent(f"""\
        # written by bench/dispatcher.py: the synthetic open pit, {size} x {size} cells
        name = "pit{size}"

        [terrain.synthetic]
        size = {size}
        cell_size = {cell!r}
        seed = {seed}
        """))
    return path


def bench_pit_memory(workers: int, site_path: Path, log_dir: Path) -> dict[str, Any]:
    """Start the service on a big pit, plan on every worker, then take the memory snapshot."""
    from dispatcher.protocol import Route, decode

    name = site_path.stem
    log.info("== %s, --workers %d: memory", name, workers)
    out: dict[str, Any] = {"site": name, "workers": workers}
    with Server(str(site_path), workers, log_dir) as server, \
            Client(server.endpoint, name) as client:
        out["memory_idle"] = memory_snapshot(server.pid)
        wait_ready(client, request_bytes(f"ready-{name}", "nowhere", "crusher"))
        tree = process_tree(server.pid)
        before = cpu_times(server.pid)
        rids = [f"pit-w{workers}-{i}" for i in range(len(PIT_REQUESTS))]
        payloads = [request_bytes(rid, a, b, alg)
                    for rid, (a, b, alg) in zip(rids, PIT_REQUESTS, strict=True)]
        # all in flight at once: the pool sends each new job to the least-loaded worker
        t0 = time.perf_counter()
        handlers = [client.issue(p) for p in payloads]
        routes = []
        for (a, b, alg), h in zip(PIT_REQUESTS, handlers, strict=True):
            kind, data = client.drain(h)
            row: dict[str, Any] = {"from": a, "to": b,
                                   "algorithm": alg or "site default (improved)",
                                   "e2e_ms": (time.perf_counter() - t0) * 1e3}
            if kind == "ok":
                r = decode(Route, data)
                row.update(plan_ms=r.plan_ms, nodes_expanded=r.nodes_expanded,
                           cache_hit=r.cache_hit, algorithm_used=r.algorithm)
            else:
                row["error"] = (error_code(data, message=True) if kind == "err"
                                else "no reply")
            routes.append(row)
        cpu = _cpu_delta(before, cpu_times(server.pid), tree)
        out["routes"] = routes
        out["worker_cpu_s"] = cpu["workers"]
        out["every_worker_planned"] = (len(cpu["workers"]) == workers
                                       and all(t >= 0.05 for t in cpu["workers"]))
        out["memory"] = memory_snapshot(server.pid)
    out["server"] = server.summary()
    m = out["memory"]
    log.info("   Σ PSS %.0f MB, Σ terrain PSS %.0f MB, block %.0f MB, worker CPU %s s",
             m["sum_pss"] / 1e6, m["sum_terrain_pss"] / 1e6, m["block_bytes"] / 1e6,
             [round(t, 2) for t in out["worker_cpu_s"]])
    return out


# --------------------------------------------------------------------------- targets
def workers_label(w: int) -> str:
    """``1 worker``, ``2 workers``, or for 0 the in-process threads (the default)."""
    return f"{w} worker{'s' if w > 1 else ''}" if w else "threads (`--workers 0`, the default)"


def _wcol(w: int) -> str:
    """The "workers" column of a table: the count, or 0 marked as the default's threads."""
    return str(w) if w else "0 (threads, default)"


def _pool_name(d: dict[str, Any]) -> str:
    return d.get("pool_hop", {}).get("pool") or ("ProcessPool" if d["workers"] else "ThreadPool")


def _rps_note(c: dict[str, Any]) -> str:
    """A cached-reply measurement in a few words: runs, errors, misses, server CPU."""
    per = c["cpu_s"]["server"] / c["requests"] * 1e6 if c["requests"] else None
    return (f"median of {len(c['runs'])} runs ({fmt(c['replies_per_s_min'], ',.0f')}–"
            f"{fmt(c['replies_per_s_max'], ',.0f')}); {c['errors']} errors, "
            f"{c['cache_misses']} misses; server CPU {fmt(per, ',.0f')} µs per reply, busiest "
            f"server thread "
            f"{_share(c['cpu_s'].get('server_busiest_thread', 0.0), c['elapsed_s'])} of a core; "
            f"other jobs {c['cpu_s'].get('other_jobs', 0.0):.1f} CPU s in "
            f"{c['elapsed_s']:.1f} s")


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets, judged at the default (``--workers 0``); memory for worker processes.

    The latency target uses e2e − ``plan()`` alone (the figure the docs quote); e2e − the
    reply's ``plan_ms`` is given in its note and in the latency table.
    """
    out: list[dict[str, Any]] = []

    def add(target: str, measured: float | None, holds: bool | None, unit: str,
            note: str = "") -> None:
        out.append({"target": target, "measured": measured, "unit": unit,
                    "holds": None if measured is None else holds, "note": note})

    demo = {d["workers"]: d for d in res["demo"]}
    at = workers_label(DEFAULT_WORKERS)
    d = demo.get(DEFAULT_WORKERS)
    added = f"latency added at p50 <= {TARGET_ADDED_P50_MS:g} ms, e2e − `plan()` alone, {at}"
    cached = (f"cached replies >= {TARGET_CACHED_RPS:,.0f}/s with {CACHED_IN_FLIGHT} in flight, "
              f"{at}")
    if d is None:
        missing = f"`--workers` did not include {DEFAULT_WORKERS}"
        add(added, None, None, "ms", missing)
        add(cached, None, None, "/s", missing)
    else:
        lt = d["latency"]
        uncached = lt["cache_hits"] == 0 and lt["errors"] == 0
        v = lt["added_alone_ms"]["p50"]
        hop = d.get("pool_hop", {}).get("hop_ms", {}).get("p50")
        add(added, v, v is not None and v <= TARGET_ADDED_P50_MS, "ms",
            f"p99 {fmt_ms(lt['added_alone_ms']['p99'])} ms; e2e − the reply's `plan_ms` "
            f"(the second measure, not judged): p50 {fmt_ms(lt['added_reply_ms']['p50'])} / "
            f"p99 {fmt_ms(lt['added_reply_ms']['p99'])} ms; {lt['ok']} unique requests, "
            f"{lt['cache_hits']} cache hits"
            + ("" if uncached else "; NOT all uncached successes")
            + f"; sequential floor p50: cache hit {fmt_ms(d['floor_hit']['e2e_ms']['p50'])} ms,"
              f" `{_pool_name(d)}` hop alone (submit → done − plan_ms) {fmt_ms(hop)} ms")
        c = d["cached"]
        v = c["replies_per_s"]
        add(cached, v, v is not None and v >= TARGET_CACHED_RPS, "/s", _rps_note(c))
    f_lat = (f"p50 e2e of a field route (`exact`, a fresh start cell to a named location, "
             f"sequential, uncached) <= {TARGET_FIELD_P50_MS:g} ms, {at}")
    f_rps = (f"distinct (uncached) field routes >= {TARGET_FIELD_RPS:,.0f}/s, "
             f"{FIELD_IN_FLIGHT} in flight, {at}")
    if d is None or "field_latency" not in d:
        missing = (f"`--workers` did not include {DEFAULT_WORKERS}" if d is None
                   else "field routes not measured in this run")
        add(f_lat, None, None, "ms", missing)
        add(f_rps, None, None, "/s", missing)
    else:
        fl, ft = d["field_latency"], d["field_tput"]
        clean = (fl["errors"] == 0 and fl["cache_hits"] == 0 and fl["cost_mismatch"] == 0
                 and fl["method_field"] == fl["requests"])
        v = fl["e2e_ms"]["p50"]
        add(f_lat, v, clean and v is not None and v <= TARGET_FIELD_P50_MS, "ms",
            f"p95 {fmt_ms(fl['e2e_ms']['p95'])} / p99 {fmt_ms(fl['e2e_ms']['p99'])} ms; reply "
            f"`plan_ms` p50 {fmt_ms(fl['plan_ms_reply']['p50'])} ms; {fl['requests']} requests: "
            f"{fl['method_field']} `method` field, {fl['cache_hits']} cache hits, "
            f"{fl['errors']} errors, {fl['cost_mismatch']} costs differing from `exact` here"
            + ("" if clean else "; NOT all clean uncached field routes"))
        fails = sum(ft["sample_checks"]["failing"].values())
        clean = (ft["errors"] == 0 and ft["cache_hits"] == 0 and fails == 0
                 and ft["method_replies"] == ft["requests"])
        v = ft["replies_per_s"]
        add(f_rps, v, clean and v is not None and v >= TARGET_FIELD_RPS, "/s",
            f"median of {len(ft['runs'])} runs ({fmt(ft['replies_per_s_min'], ',.0f')}–"
            f"{fmt(ft['replies_per_s_max'], ',.0f')}); {ft['method_replies']:,} of "
            f"{ft['requests']:,} replies `method` field, {ft['cache_hits']} cache hits, "
            f"{ft['errors']} errors; {ft['sample_checks']['decoded']} decoded samples, "
            f"{fails} failing (cost against `exact` here); busiest server thread "
            f"{_share(ft['cpu_s'].get('server_busiest_thread', 0.0), ft['elapsed_s'])} of a "
            f"core" + ("" if clean else "; NOT all clean uncached field routes"))
    errs = sum(d["cached"]["errors"] for d in demo.values())
    add("cached-reply runs without errors (every `--workers` count)", float(errs), errs == 0,
        "errors", f"{sum(d['cached']['requests'] for d in demo.values()):,} requests")
    pits = res.get("pit_memory") or []
    by = {p["workers"]: p for p in pits}
    if 1 in by and 2 in by:
        m1, m2 = by[1]["memory"], by[2]["memory"]
        block = m2["block_allocated"]
        planned = by[1]["every_worker_planned"] and by[2]["every_worker_planned"]
        t1, t2 = m1["sum_terrain_pss"], m2["sum_terrain_pss"]
        once = planned and t2 <= min(block * 1.01, t1 * 1.02 + 1e6)
        site = pits[0]["site"]
        add(f"worker processes: terrain counted once ({site}): Σ terrain PSS with 2 workers "
            f"<= with 1 worker (+2 %) and <= the block", t2 / 1e6, once, "MB",
            f"1 worker {t1 / 1e6:.0f} MB; the 2 workers map "
            + " + ".join(f"{x / 1e6:.0f}" for x in m2["worker_terrain_rss"])
            + f" MB of it (RSS); block {block / 1e6:.0f} MB; every worker planned: "
            + ("yes" if planned else "no"))
        grow = m2["host_total"] - m1["host_total"]
        add(f"worker processes: Σ PSS grows by less than one terrain block per extra worker "
            f"({site})", grow / 1e6, planned and grow < block, "MB",
            f"block {block / 1e6:.0f} MB; the second worker's own memory (USS without the "
            f"terrain) {_mb(max(m2['worker_uss_excl_terrain'], default=None))} MB")
    return out


def comparison(res: dict[str, Any]) -> list[list[Any]]:
    """The two targets' measures for every `--workers` count (rows for the report)."""
    rows = []
    for d in res["demo"]:
        lt, c = d["latency"], d["cached"]
        kind = "worker processes, crash isolation" if d["workers"] else "threads, the default"
        rows.append([_wcol(d["workers"]), kind,
                     fmt_ms(lt["added_alone_ms"]["p50"]), fmt_ms(lt["added_reply_ms"]["p50"]),
                     fmt(c["replies_per_s"], ",.0f")])
    return rows


# --------------------------------------------------------------------------- report
def _mb(v: Any) -> str:
    return "—" if v is None else f"{v / 1e6:,.1f}"


def _share(part: float, whole: float) -> str:
    return f"{part / whole * 100:.0f} %" if whole else "—"


def _pp(s: dict[str, Any]) -> str:
    return f"{fmt_ms(s['p50'])} / {fmt_ms(s['p99'])}"


def field_section(res: dict[str, Any]) -> list[str]:
    """The report's "Field routes" section (empty list if they were not measured)."""
    st = res["settings"]
    d = next((d for d in res["demo"] if d["workers"] == DEFAULT_WORKERS
              and "field_latency" in d), None)
    L: list[str] = ["## Field routes (demo site, `--workers 0`)", ""]
    if d is None:
        return [*L, "Not measured in this run (`--workers` without 0, or an older run).", ""]
    fr, fl, ft = d["fields_ready"], d["field_latency"], d["field_tput"]
    names = sorted(fr["first_field_after_serving_s"])
    L.append(textwrap.dedent(f"""\
        A RouteRequest with `algorithm: "exact"` whose start or goal is a named location's
        cell is answered from that location's distance field (one exact single-source
        search over the terrain, built by the server in the background when the terrain
        loads): the route is read out with no search, `method: "field"`,
        `nodes_expanded` 0. Measured on the same server as the phases above, at the
        default `--workers 0` only: worker processes (`--workers N`) map the same
        fields from shared memory (tested in tests/dispatcher/test_pool_fields.py) but
        are not timed here, so they have no rows.

        - Ready: right after the server first answered (before the warm-up of the phases
          above, so they all ran with the fields built), `exact` requests from fresh cells
          to each of the {len(names)} named locations in turn ({', '.join(names)}), one a
          location a round, 20 ms apart, until each had been answered from its field
          (bounded: {st.get('field_ready_polls_max', FIELD_READY_POLLS)} requests,
          {FIELD_READY_TIMEOUT_S:.0f} s). Ready = the reply that completed the set,
          counted from the moment this process read the server's `serving` line.
        - Latency: after the phases above and the memory snapshot (so their route-cache
          contents are what the memory table measured), {FIELD_WARMUP} field requests as
          warm-up, then {st['field_requests']} sequential requests, each from a fresh
          random reachable cell (never used by any request before: the cache key includes
          the start cell, so none is cached) to a named location taken round-robin,
          `algorithm: "exact"`, profile `loaded`. e2e as for the latency phase. Every
          reply decoded after timing: `method` must be `field`, `cache_hit` false,
          `nodes_expanded` 0, the request id its own, and the cost equal (relative
          1e-9) to `planner.plan(..., PlanOptions(algorithm="exact"))` run in this
          process (an independent search, after the timing).
        - Throughput: {st['reps']} run(s) of {st['field_tput_requests']:,} more distinct
          requests of the same kind, W = {FIELD_IN_FLIGHT} (the sliding window of the
          planning-bound phase). Every reply checked while timing (`"method":"field"`,
          `cache_hit`, request id, error replies by code); about 50 a run decoded after,
          their costs checked against `exact` here as above.
        - Where the time goes: the server's own steps timed in this process on the same
          {st['field_requests']} requests, with fields built here (not the server's):
          `planner.answer.answer()` (the read-out: resolving the points, the field lookup,
          the descent and the route's metrics), `planned_part()` (the JSON of the planned
          part, which the pool's thread encodes) and `route_json()` (the reply around it,
          spliced on the pool's thread)."""))
    L.append("")
    m = fr.get("metrics_after_ready") or {}
    L.append(f"Fields ready **{fr['ready_after_serving_s']:.2f} s** after `serving` "
             f"({fr['polls']} requests, by method: "
             + ", ".join(f"{k} {v}" for k, v in sorted(fr["poll_methods"].items()))
             + f"; the first request {fr['serving_to_first_poll_s']:.2f} s after `serving`); "
             f"each location's first field reply at "
             + ", ".join(f"{n} {fr['first_field_after_serving_s'][n]:.2f} s" for n in names)
             + f". The server's next Metrics message: fields_ready {m.get('fields_ready')}, "
               f"fields_pending {m.get('fields_pending')}, field_mb {fmt(m.get('field_mb'), '.1f')}"
               f". Server startup to `serving`: {d['server']['startup_s']:.1f} s.")
    built = [line.split(" ", 3)[-1] for line in fr.get("server_log", [])
             if "fields of terrain" in line]
    if built:
        L.append("")
        L.append("The server's log: `" + built[-1] + "`.")
    L.append("")
    L.append("### Latency (sequential, uncached)")
    L.append("")
    e, pm, ad = fl["e2e_ms"], fl["plan_ms_reply"], fl["added_reply_ms"]
    L.append(md_table(
        ["requests", "method field", "cache hits", "errors", "costs ≠ `exact`",
         "e2e p50 / p95 / p99 ms", "reply plan_ms p50 / p99", "e2e − plan_ms p50 / p99",
         "waypoints (mean)", "reply kB (mean)"],
        [[fl["requests"], fl["method_field"], fl["cache_hits"],
          ", ".join(f"{k} {v}" for k, v in fl["error_codes"].items()) or "0",
          fl["cost_mismatch"],
          f"{fmt_ms(e['p50'])} / {fmt_ms(e['p95'])} / {fmt_ms(e['p99'])}",
          _pp(pm), _pp(ad), fmt(fl["mean_waypoints"], ".0f"),
          fmt(fl["mean_reply_bytes"] / 1e3 if fl["mean_reply_bytes"] else None, ".1f")]]))
    L.append("")
    h = fl["here_ms"]
    L.append(f"Wrong request ids {fl['wrong_request_id']}; replies with `nodes_expanded` ≠ 0: "
             f"{fl['nonzero_expanded']}. The same requests' steps in this process (no Zenoh, "
             f"no pool), p50 / p99 ms: `answer()` {_pp(h['answer'])}, `planned_part()` "
             f"{_pp(h['planned_part'])}, `route_json()` {_pp(h['route_json'])}; for "
             f"comparison the sequential floor above: a cache hit (no pool, no read-out) "
             f"{fmt_ms(d['floor_hit']['e2e_ms']['p50'])} ms p50 e2e, the `ThreadPool` hop "
             f"alone {fmt_ms(d.get('pool_hop', {}).get('hop_ms', {}).get('p50'))} ms.")
    L.append("")
    L.append(f"### Throughput (distinct requests, {FIELD_IN_FLIGHT} in flight)")
    L.append("")
    body = []
    for i, r in enumerate(ft["runs"]):
        cpu = r["cpu_s"]
        body.append([i + 1, f"{r['requests']:,}", fmt(r["replies_per_s"], ",.0f"),
                     fmt_ms(r["latency_ms"]["p50"]), fmt_ms(r["latency_ms"]["p99"]),
                     f"{r['method_replies']:,}", r["cache_hits"],
                     ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "0",
                     f"{cpu['server']:.1f} / {cpu['load_generator']:.1f} / "
                     f"{r['elapsed_s']:.1f}",
                     f"{cpu['server_busiest_thread']['cpu_s']:.1f} "
                     f"({cpu['server_busiest_thread']['name']})",
                     fmt(cpu.get("other_jobs"), ".1f"),
                     fmt(cpu["server"] / r["requests"] * 1e6 if r["requests"] else None,
                         ",.0f"), r["loadavg_1m_before"]])
    L.append(md_table(["run", "requests", "replies/s", "p50 ms", "p99 ms", "method field",
                       "cache hits", "errors", "CPU s: server / load gen. / wall",
                       "busiest server thread CPU s", "other jobs' CPU s",
                       "server CPU µs / request", "load avg (1 min) before"], body))
    L.append("")
    sc = ft["sample_checks"]
    L.append(f"Median {fmt(ft['replies_per_s'], ',.0f')} replies/s over {len(ft['runs'])} "
             f"run(s) ({fmt(ft['replies_per_s_min'], ',.0f')}–"
             f"{fmt(ft['replies_per_s_max'], ',.0f')}); wrong request ids "
             f"{ft['wrong_request_id']}; {sc['decoded']} decoded samples, failing: "
             + ", ".join(f"{k} {v}" for k, v in sc["failing"].items())
             + ". Mean reply "
             + f"{fmt(ft['mean_reply_bytes'] / 1e3 if ft['mean_reply_bytes'] else None, '.1f')}"
             + " kB.")
    me = d.get("field_metrics_end") or {}
    if me:
        L.append("")
        L.append("The server's Metrics after the field phases: plans by method "
                 + ", ".join(f"{k} {v:,}" for k, v in sorted((me.get("plans") or {}).items()))
                 + f" (every field request of this section: the "
                   f"{fr['poll_methods'].get('field', 0)} ready polls answered from a field, "
                   f"{FIELD_WARMUP} warm-up, {fl['requests']} + {ft['requests']:,} timed); "
                   f"fields_ready {me.get('fields_ready')}, fields_pending "
                   f"{me.get('fields_pending')}.")
    L.append("")
    return L


def write_report(res: dict[str, Any], path: Path) -> None:
    env, st = res["env"], res["settings"]
    L: list[str] = []
    L.append("# Dispatcher benchmark")
    L.append("")
    L.append(f"Written by `bench/dispatcher.py` ({'quick smoke run' if st['quick'] else 'full run'}"
             f"): `{st['command']}`, {env['date_utc']} UTC, {st['wall_s']:.0f} s in all. "
             f"Service and load generator are separate processes on the same shared 2-core "
             f"machine (load average {env['loadavg_at_start']} at the start, "
             f"{st['loadavg_at_end']} at the end; other jobs ran at the same time), so "
             f"throughput differences under about 20 % are noise.")
    L.append("")
    L += environment_section(env)
    L.append("## Method")
    L.append("")
    pit_line = (f" Big pit: a site file with `[terrain.synthetic] size = {st['pit_size']}, "
                f"cell_size = {st['pit_cell']:g}, seed = {st['seed']}` (no other table), "
                f"snapshots once the server is ready (idle) and after {len(PIT_REQUESTS)} "
                f"location-to-location requests sent at once (the pool gives each new job to "
                f"the least-loaded worker), a worker counted as having planned when its CPU "
                f"time grew by ≥ 0.05 s. These requests name `astar`, which finishes floor → "
                f"rim within the default budget; the last one uses the site's defaults."
                if st["pit_size"] else
                " No big pit in this run (`--pit-size 0`).")
    L.append(textwrap.dedent(f"""\
        - Service: `pitdispatch serve --site SITE --listen tcp/127.0.0.1:<free port>
          --workers N` as a subprocess (embedded Zenoh router, loopback only, multicast
          scouting off; default settings otherwise: queue bound 256, route cache 10,000
          entries), started afresh for each N and site, ready when it prints its `serving`
          line, stopped with SIGINT. Load generator: this process, one raw Zenoh client
          session connected to that endpoint, `session.get("{PREFIX}/SITE/plan",
          FifoChannel(4), payload=RouteRequest JSON)`; payloads are encoded before timing.
        - Requests: seeded ({st['seed']}) random cells of the demo site connected to the
          crusher under the 15 % grade limit; no cell is used twice in a run, so every
          planned request is unique (the cache key is terrain version, cells, profile and
          options; the request id is not part of it). Profile `loaded`, the site's planner
          defaults (`improved`, eq. 7, dynamic alpha).
        - Latency: {st['latency_requests']} requests, one at a time. For each, `plan()` in this
          process with `builtin_site("demo").planner.options()` (the options the service
          uses), then the same request through the service. e2e = `get` issued → its
          reply received (the answer; zenoh's final message follows it and is drained
          before the next request). Added = e2e − the wall time of `plan()` alone for
          the same request (the target's measure) and e2e − the reply's `plan_ms` (the
          planner's own figure in the pool's thread or worker). Every reply is decoded
          after timing: its `cache_hit` flag, request id, cost (against `plan()` alone)
          and terrain version are checked.
        - Floor: {st['floor_requests']} sequential requests answered without planning: an
          error reply (`unknown_location`) and a cache hit (latency requests repeated under
          new request ids); e2e measured as above.
        - Throughput: a sliding window of W outstanding gets, drained oldest first; a new get
          is issued as each reply is drained. Replies/s = requests / wall time of the run.
          Latency is get issued → reply drained, so it includes waiting behind older
          outstanding gets. Each reply is checked while timing (request id, `cache_hit`
          flag, error replies counted by code); about 50 per run are fully decoded after.
          CPU seconds are user + system from `/proc/<pid>/stat` over the timed runs
          (the busiest server thread from `/proc/<pid>/task/*/stat`); "other jobs" is the
          host's busy CPU time from `/proc/stat` minus that of the server, its children and
          this process: the other work on the shared machine during the runs.
          Planning-bound: {st['reps']} run(s) of {st['planning_requests']} unique requests,
          W = {PLAN_IN_FLIGHT}. Cached: {CACHED_ROUTES} routes planned once, then
          {st['reps']} run(s) of {st['cached_requests']:,} requests cycling over them (new
          request ids), W = {CACHED_IN_FLIGHT}.
        - Memory: `/proc/<pid>/smaps_rollup` of the server and every descendant (with
          worker processes: the multiprocessing forkserver, the resource tracker, the
          workers); USS = Private_Clean
          + Private_Dirty. Terrain PSS: the `Pss` of the process's mappings of
          `/dev/shm/pitdispatch_*` (from `/proc/<pid>/smaps`). Host total = Σ PSS − Σ terrain
          PSS + the block's allocated bytes, i.e. the terrain counted exactly once whether
          mapped or not. Demo: after the throughput runs (every worker planned there: its CPU
          time in the planning-bound runs).{pit_line}
        - Pools: `--workers 0`, the default, plans in threads of the server process (a
          `ThreadPool`, one thread per core; the kernels release the GIL). `--workers N`
          plans in N worker processes over one shared-memory terrain (a `ProcessPool`),
          the option for crash isolation: a crash in a kernel takes down one worker, not
          the service. The issue's targets are judged at the default; the worker-process
          rows are measured beside it for comparison, and the memory targets (terrain
          counted once) are theirs.
        - Field routes (`--workers 0` only): see "Field routes" below."""))
    L.append("")

    demo = res["demo"]
    L.append("## Latency added by the service (demo site, sequential, uncached)")
    L.append("")
    body = []
    for d in demo:
        lt = d["latency"]
        body.append([_wcol(d["workers"]), lt["requests"], lt["ok"],
                     lt["cache_hits"],
                     _pp(lt["alone_ms"]), _pp(lt["plan_ms_reply"]), _pp(lt["e2e_ms"]),
                     _pp(lt["added_reply_ms"]), _pp(lt["added_alone_ms"])])
    L.append(md_table(["workers", "requests", "routes", "cache hits",
                       "plan() alone p50 / p99 ms", "reply plan_ms p50 / p99",
                       "e2e p50 / p99", "added: e2e − plan_ms p50 / p99",
                       "added: e2e − plan() alone p50 / p99 (the target's)"], body))
    L.append("")
    lt0 = demo[0]["latency"]
    checks = [f"{d['latency']['wrong_request_id']} wrong request ids, "
              f"{d['latency']['cost_mismatch']} costs differing from `plan()` alone "
              f"({workers_label(d['workers'])})" for d in demo]
    L.append(f"Mean route {fmt(lt0['mean_waypoints'], '.0f')} waypoints, reply "
             f"{fmt(lt0['mean_reply_bytes'] / 1e3 if lt0['mean_reply_bytes'] else None, '.1f')}"
             f" kB; terrain version in the replies {', '.join(lt0['terrain_versions'])} "
             f"(this process: {lt0['local_terrain_version']}); " + "; ".join(checks) + ".")
    L.append("")
    L.append("### Where the added latency goes (sequential)")
    L.append("")
    L.append("Replies the service sends without planning, the planner pool's own hop (the "
             "service's pool, a `ThreadPool` for the default or a `ProcessPool` for worker "
             "processes, started in this process on the same requests, one at a time, the "
             "first 8 left out as warm-up; submit → the `done` callback, whose outcome "
             "carries the encoded route the service replies with), and the planned path "
             "through the service.")
    L.append("")
    body = []
    for d in demo:
        for key, what in (("floor_error", "error reply (`unknown_location`)"),
                          ("floor_hit", "cache hit (a route)")):
            f = d[key]
            replies = ", ".join(f"{k} {v}" for k, v in sorted(f["replies"].items()))
            body.append([what, _wcol(d["workers"]), f["requests"], replies,
                         fmt_ms(f["e2e_ms"]["p50"]), fmt_ms(f["e2e_ms"]["p99"])])
        ph = d.get("pool_hop")
        if ph:
            body.append([f"`{_pool_name(d)}` alone in this process, no Zenoh: submit → done "
                         "− plan_ms", _wcol(d["workers"]), ph["hop_ms"]["n"],
                         f"ok {ph['hop_ms']['n']}",
                         fmt_ms(ph["hop_ms"]["p50"]), fmt_ms(ph["hop_ms"]["p99"])])
        lt = d["latency"]
        body.append(["planned (uncached), e2e − plan_ms", _wcol(d["workers"]),
                     lt["ok"],
                     f"ok {lt['ok']}", fmt_ms(lt["added_reply_ms"]["p50"]),
                     fmt_ms(lt["added_reply_ms"]["p99"])])
    L.append(md_table(["path", "workers", "requests", "replies", "p50 ms", "p99 ms"], body))
    L.append("")

    def tput_rows(key: str) -> list[list[Any]]:
        rows = []
        base = next((d[key]["replies_per_s"] for d in demo if d["workers"] == 1), None)
        for d in demo:
            t = d[key]
            cpu = t["cpu_s"]
            errs = ", ".join(f"{k} {v}" for k, v in t["error_codes"].items()) or "0"
            row = [_wcol(d["workers"]), t["window"], f"{t['requests']:,}",
                   fmt(t["replies_per_s"], ",.0f"),
                   f"{fmt(t['replies_per_s_min'], ',.0f')}–{fmt(t['replies_per_s_max'], ',.0f')}",
                   fmt_ms(t["latency_ms"]["p50"]), fmt_ms(t["latency_ms"]["p99"]), errs,
                   f"{t['cache_hits']:,}",
                   f"{cpu['server']:.1f} / "
                   + (" + ".join(f"{w:.1f}" for w in cpu["workers"]) or "—")
                   + f" / {cpu['load_generator']:.1f} / {t['elapsed_s']:.1f}",
                   f"{cpu.get('server_busiest_thread', 0.0):.1f}",
                   fmt(cpu.get("other_jobs"), ".1f"),
                   fmt(cpu["server"] / t["requests"] * 1e6 if t["requests"] else None, ",.0f")]
            if key == "planning":
                row.insert(5, fmt(t["replies_per_s"] / base if base else None, ".2f"))
            rows.append(row)
        return rows

    cpu_head = "CPU s: server / workers / load gen. / wall"
    L.append(f"## Planning-bound throughput (demo site, unique requests, {PLAN_IN_FLIGHT} in "
             f"flight)")
    L.append("")
    L.append(md_table(["workers", "in flight", "requests", "routes/s (median)", "runs min–max",
                       "speed-up vs 1 worker", "p50 ms", "p99 ms", "errors", "cache hits",
                       cpu_head, "busiest server thread CPU s", "other jobs' CPU s",
                       "server CPU µs / request"], tput_rows("planning")))
    L.append("")
    L.append(f"## Cached-reply throughput (demo site, {CACHED_IN_FLIGHT} in flight)")
    L.append("")
    L.append(md_table(["workers", "in flight", "requests", "replies/s (median)", "runs min–max",
                       "p50 ms", "p99 ms", "errors", "cache hits", cpu_head,
                       "busiest server thread CPU s", "other jobs' CPU s",
                       "server CPU µs / request"], tput_rows("cached")))
    L.append("")
    c0 = demo[0]["cached"]
    kb = c0["mean_reply_bytes"] / 1e3 if c0["mean_reply_bytes"] else None

    def busy(d: dict[str, Any]) -> str:
        c = d["cached"]["cpu_s"]
        t = c.get("server_busiest_thread", 0.0)
        return (f"With {workers_label(d['workers'])} the server used "
                f"{c['server']:.1f} CPU s in {d['cached']['elapsed_s']:.1f} s of runs, its "
                f"busiest OS thread {t:.1f} s, i.e. "
                f"{_share(t, d['cached']['elapsed_s'])} of one core.")

    L.append(f"Mean reply {fmt(kb, '.1f')} kB (a JSON Route with its waypoints). Wrong "
             f"request ids: "
             + ", ".join(f"{d['cached']['wrong_request_id']} ({workers_label(d['workers'])})"
                         for d in demo)
             + "; decoded samples failing the check: "
             + ", ".join(f"{d['cached']['bad_samples']} ({workers_label(d['workers'])})"
                         for d in demo)
             + ". A cached reply never reaches the planner pool: on zenoh's own receive "
               "thread (the "
               "plan queryable is `direct`) the server decodes the request, resolves the "
               "points, looks the route up and replies with the cached encoded route, its "
               "header and request id spliced in (no Route model is built). "
             + " ".join(busy(d) for d in demo))
    L.append("")

    L += field_section(res)

    L.append("## Memory")
    L.append("")
    body = []
    entries: list[tuple[str, int, dict[str, Any], Any]] = [
        ("demo (after the runs)", d["workers"], d["memory"],
         {"every_worker_planned": len(d["planning"]["cpu_s"]["workers"]) == d["workers"]
          and all(t >= 0.05 for t in d["planning"]["cpu_s"]["workers"])}
         if d["workers"] else None) for d in demo]
    for p in res.get("pit_memory") or []:
        entries.append((f"{p['site']} (idle, after start)", p["workers"], p["memory_idle"],
                        None))
        entries.append((f"{p['site']} (after {len(p['routes'])} routes)", p["workers"],
                        p["memory"], p))

    def each(values: list[Any]) -> str:
        return " + ".join(_mb(x) for x in values) or "—"

    for label, w, m, p in entries:
        planned = "—" if p is None else ("yes" if p["every_worker_planned"] else "**no**")
        body.append([label, _wcol(w), _mb(m["sum_pss"]), _mb(m["server_pss"]),
                     each(m["worker_pss"]),
                     each(m["worker_uss_excl_terrain"]), each(m["worker_terrain_rss"]),
                     each(m["worker_terrain_pss"]), _mb(m["sum_terrain_pss"]),
                     _mb(m["block_bytes"]), _mb(m["host_total"]), planned])
    L.append(md_table(["site", "workers", "Σ PSS MB", "server PSS", "worker PSS",
                       "worker USS without terrain", "worker terrain RSS",
                       "worker terrain PSS", "Σ terrain PSS", "shm block MB",
                       "host total MB (terrain once)", "every worker planned"], body))
    L.append("")
    pits = {p["workers"]: p for p in res.get("pit_memory") or []}
    if 1 in pits and 2 in pits:
        m1, m2 = pits[1]["memory"], pits[2]["memory"]
        block = m2["block_allocated"]
        grow = m2["host_total"] - m1["host_total"]
        L.append(
            f"On {pits[1]['site']} the shared blocks (the terrain's: elevation, blocked mask "
            f"and the move graph; and each distance field built by then, 32 MB at 2000²; one "
            f"tmpfs file each) hold {block / 1e6:.0f} MB. Their pages mapped by the "
            f"processes sum to {m1['sum_terrain_pss'] / 1e6:.0f} MB of PSS with 1 worker and "
            f"{m2['sum_terrain_pss'] / 1e6:.0f} MB with 2, while each of the 2 workers maps "
            f"{each(m2['worker_terrain_rss'])} MB of it: the same pages, counted once and "
            f"split between the workers. (A shared-memory page mapped by one process only is "
            f"private to it, so with 1 worker the terrain shows in its USS; the USS column "
            f"leaves the terrain mapping out.) The second worker adds {grow / 1e6:.0f} MB to "
            f"the host total: its own interpreter, numpy and numba, and the search arrays each "
            f"planning thread keeps (`planner.kernels.workspace`: 28 bytes a cell a side, "
            f"touched pages only; about 130 MB after a two-sided search at 2000²) (USS "
            f"without the shared blocks {each(m2['worker_uss_excl_terrain'])} MB for the two "
            f"workers), less what the "
            f"others' PSS drops as the shared libraries are split one way more; a private "
            f"terrain copy per worker would add up to {block / 1e6:.0f} MB more each. Startup "
            f"to the `serving` line: "
            + ", ".join(f"{p['server']['startup_s']:.1f} s ({workers_label(w)})"
                        for w, p in sorted(pits.items()))
            + " (terrain generation, move graph, shared-memory block, workers ready).")
        L.append("")
        L.append(f"The {len(PIT_REQUESTS)} requests sent at once on {pits[1]['site']} (e2e from "
                 f"sending all of them):")
        L.append("")
        L.append(md_table(
            ["workers", "route", "algorithm", "result", "nodes expanded", "e2e ms",
             "worker CPU s"],
            [[w, f"{r['from']} → {r['to']}", r["algorithm"],
              f"plan_ms {fmt_ms(r.get('plan_ms'))}" if "error" not in r
              else f"error `{r['error']}`",
              fmt(r.get("nodes_expanded"), ","), fmt_ms(r.get("e2e_ms")),
              " + ".join(f"{t:.2f}" for t in p["worker_cpu_s"]) if i == 0 else ""]
             for w, p in sorted(pits.items()) for i, r in enumerate(p["routes"])]))
        L.append("")
    L.append("### Processes")
    L.append("")
    body = []
    for label, w, m, _ in entries:
        for pr in m["processes"]:
            body.append([label, _wcol(w), pr["role"], pr["pid"], _mb(pr["rss"]),
                         _mb(pr["pss"]), _mb(pr["uss"]), _mb(pr["uss_excl_terrain"]),
                         _mb(pr["terrain_rss"]), _mb(pr["terrain_pss"])])
    L.append(md_table(["site", "workers", "process", "pid", "RSS MB", "PSS MB", "USS MB",
                       "USS without terrain", "terrain RSS", "terrain PSS"], body))
    L.append("")
    left = [f"{s['cmd'].split('--site ')[1].split()[0]} w{s['cmd'].split('--workers ')[1]}: "
            f"{s['shm_left_after_stop']}" for s in res["servers"] if s["shm_left_after_stop"]]
    codes = sorted({s["exit_code"] for s in res["servers"]}, key=str)
    L.append(f"Every server stopped on SIGINT with exit code(s) {codes} "
             f"(slowest stop {max(s['stop_s'] for s in res['servers']):.1f} s); shared-memory "
             f"blocks left in {SHM_DIR} after stopping: "
             + ("none" if not left else "; ".join(left)) + ".")
    L.append("")

    L.append(f"## Targets (2-core machine, at the default `--workers {DEFAULT_WORKERS}`)")
    L.append("")
    body = []
    for t in res["targets"]:
        holds = "not measured" if t["holds"] is None else ("yes" if t["holds"] else "**no**")
        v = t["measured"]
        meas = "—" if v is None else (f"{v:,.0f} {t['unit']}" if abs(v) >= 100
                                      else f"{v:.3g} {t['unit']}")
        body.append([t["target"], meas, holds, t["note"]])
    L.append(md_table(["target", "measured", "holds", "notes"], body))
    L.append("")
    L.append("The latency row uses e2e − `plan()` alone; e2e − the reply's `plan_ms` is in "
             "its note. For comparison, not target rows: both targets' measures for every "
             "configuration measured, the worker processes (`--workers N`) being the option "
             "for crash isolation.")
    L.append("")
    L.append(md_table(["workers", "configuration", "added p50 ms: e2e − `plan()` alone",
                       "added p50 ms: e2e − reply `plan_ms`",
                       f"cached replies/s, {CACHED_IN_FLIGHT} in flight"], comparison(res)))
    L.append("")
    L.append("Planning-bound throughput has no number in the issue; its table above gives "
             "routes/s for each worker count and the speed-up over 1 worker.")
    L.append("")
    path.write_text("\n".join(L))


# --------------------------------------------------------------------------- main
def _environment() -> dict[str, Any]:
    env = _common.environment()
    for dist in ("eclipse-zenoh", "pydantic"):
        try:
            env[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            env[dist] = "not installed"
    return env


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: fewer requests, one repetition, the demo site only")
    ap.add_argument("--reps", type=int, default=None,
                    help="timed runs per throughput measurement (default 3; 1 with --quick)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output directory (default bench/results; bench/results/quick with "
                         "--quick)")
    ap.add_argument("--workers", default="0,1,2",
                    help="comma-separated `serve --workers` values, measured in this order: "
                         "0 = planning threads in the server (the default, where the targets "
                         "are judged), N = N worker processes (crash isolation; the big-pit "
                         "memory is measured for these only; default 0,1,2)")
    ap.add_argument("--seed", type=int, default=0, help="request and synthetic pit seed")
    ap.add_argument("--pit-size", type=int, default=None,
                    help="memory on a synthetic pit of N x N cells (default 2000; 0 = skip, "
                         "the --quick default)")
    ap.add_argument("--pit-cell", type=float, default=1.0, help="its cell size in metres")
    ap.add_argument("--render", type=Path, default=None, metavar="JSON",
                    help="measure nothing: rewrite dispatcher.md in --out from an earlier "
                         "dispatcher.json")
    a = ap.parse_args(argv)
    a.reps = a.reps or (1 if a.quick else 3)
    if a.reps < 1:
        ap.error("--reps must be >= 1")
    a.out = a.out or (_BENCH_DIR / "results" / ("quick" if a.quick else ""))
    try:
        a.workers = [int(w) for w in a.workers.split(",") if w.strip()]
    except ValueError:
        ap.error("--workers takes comma-separated integers, e.g. 0,1,2")
    if not a.workers or min(a.workers) < 0:
        ap.error("--workers: each count must be >= 0 (0 = threads, N = worker processes)")
    if a.pit_size is None:
        a.pit_size = 0 if a.quick else 2000
    a.latency_requests = 40 if a.quick else 300
    a.floor_requests = 20 if a.quick else 100
    a.planning_requests = 150 if a.quick else 600
    a.cached_requests = 2000 if a.quick else 10_000
    a.warmup_requests = 16
    a.field_requests = 40 if a.quick else 300
    a.field_tput_requests = 500 if a.quick else 3000
    return a


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    args = parse_args(argv)
    if args.render:
        return _common.render_again(args.render, args.out / "dispatcher.md", write_report,
                                    lambda res: res.update(targets=targets(res)))
    t_start = time.perf_counter()
    from dispatcher.pool import warm_kernels
    from dispatcher.settings import ServiceSettings
    from dispatcher.site import builtin_site
    from planner import plan

    default = ServiceSettings.model_fields["workers"].default
    if default != DEFAULT_WORKERS:  # the report's text and targets name the default
        log.error("`serve --workers` defaults to %s, the bench to %s: update DEFAULT_WORKERS "
                  "and the report's text", default, DEFAULT_WORKERS)
        return 2
    env = _environment()
    _common.print_environment(env)

    site = builtin_site(SITE)
    warm_kernels()
    work = Workload.make(site, args.seed)
    plan_sets: dict[str, Any] = {
        "warm": work.pairs(args.warmup_requests, "warm"),
        "latency": work.pairs(args.latency_requests, "latency"),
        "planning": [work.pairs(args.planning_requests, f"planning{r}")
                     for r in range(args.reps)],
        "cached": work.pairs(CACHED_ROUTES, "cached")}
    if DEFAULT_WORKERS in args.workers:  # field routes: fresh start cells, not the places'
        places = set(site.terrain.locations.values())
        plan_sets["field_ready"] = work.singles(FIELD_READY_POLLS, "field_ready", places)
        plan_sets["field_warm"] = work.singles(FIELD_WARMUP, "field_warm", places)
        plan_sets["field_latency"] = work.singles(args.field_requests, "field_latency", places)
        plan_sets["field_tput"] = [work.singles(args.field_tput_requests, f"field_tput{r}",
                                                places) for r in range(args.reps)]
    for a, b in plan_sets["warm"]:  # this process's plan(): kernels and MoveGraph warm
        plan(site.terrain, a, b, site.profile("loaded"), site.planner.options())
    res: dict[str, Any] = {"env": env, "demo": [], "pit_memory": [], "servers": []}
    with tempfile.TemporaryDirectory(prefix="bench_dispatcher_") as d:
        tmp = Path(d)
        try:
            for w in args.workers:
                r = bench_demo(w, args, site, plan_sets, tmp)
                res["demo"].append(r)
                res["servers"].append(r["server"])
            if args.pit_size:
                path = pit_site_file(tmp, args.pit_size, args.pit_cell, args.seed)
                for w in (w for w in args.workers if w):
                    p = bench_pit_memory(w, path, tmp)
                    res["pit_memory"].append(p)
                    res["servers"].append(p["server"])
        except BaseException:
            for f in sorted(tmp.glob("serve_*.log")):
                log.error("server log %s:\n%s", f.name, f.read_text()[-3000:])
            raise
    res["targets"] = targets(res)
    load = os.getloadavg()
    res["settings"] = {
        "quick": args.quick, "reps": args.reps, "workers": args.workers, "seed": args.seed,
        "site": SITE, "pit_size": args.pit_size, "pit_cell": args.pit_cell,
        "latency_requests": args.latency_requests, "floor_requests": args.floor_requests,
        "planning_requests": args.planning_requests, "cached_requests": args.cached_requests,
        "cached_routes": CACHED_ROUTES, "plan_in_flight": PLAN_IN_FLIGHT,
        "cached_in_flight": CACHED_IN_FLIGHT, "get_timeout_s": GET_TIMEOUT_S,
        "field_requests": args.field_requests, "field_tput_requests": args.field_tput_requests,
        "field_in_flight": FIELD_IN_FLIGHT, "field_warmup": FIELD_WARMUP,
        "field_ready_polls_max": FIELD_READY_POLLS,
        "cells_used": work.pos, "cells_available": len(work.cells),
        "command": " ".join([".venv/bin/python", "-m", "bench.dispatcher",
                             *(sys.argv[1:] if argv is None else argv)]),
        "wall_s": time.perf_counter() - t_start, "loadavg_at_end": [round(v, 2) for v in load]}
    return _common.write_results(res, args.out, "dispatcher", write_report)


if __name__ == "__main__":
    sys.exit(main())
