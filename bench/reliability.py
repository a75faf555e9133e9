"""Reliability figures: recovery after kill -9, failover, request split, overload.

    .venv/bin/python -m bench.reliability [--parts restart,failover,split,overload]
                                          [--out bench/results]

Real processes over real Zenoh on loopback: a Python Zenoh router in this
process (so it outlives every dispatcher), ``pitdispatch serve`` children
(``--connect`` to it) and, for (a) and (b), a ``pitdispatch sim`` fleet (12
trucks, 1 h of sim time at 60x). A watcher session here timestamps every task
status and route as it arrives.

(a) restart: one ``serve`` on SQLite; after 12 tasks done, kill -9, then the
    same command again at once. Times from the kill: the new process serving,
    its first route, its first ``done``.
(b) failover: two ``serve`` (d1, d2) on one SQLite store file (the shared
    truth; PostgreSQL behaves the same, tests/faults runs it), lease TTL 5 s;
    after 12 tasks done, kill -9 of d1. Times from the kill: d2's first route
    to a truck d1 held, d2's first ``done`` of a task d1 had.
    For both: tasks the fleet sent that did not end ``done`` (lost), ``failed``
    ones, trucks given a task while another was open (duplicates), tonnes
    against trips x payload.
(c) split: N = 1, 2, 3 ``serve`` on one store; 600 uncached route requests
    (distinct random free cells of the demo site), 16 in flight; requests per
    second, and how many replies each request got (goal: exactly 1).
(d) overload: one ``serve`` on a 2000 x 2000 synthetic pit; 1,024 uncached
    requests at once, each with ``timeout_s = 8`` (the client's get gives up at
    10 s); how many were answered
    with a route, ``timeout``, ``overloaded``, how many answers came after
    their deadline (goal 0), and the server's CPU in the 20 s after the last
    answer (goal: idle: no planning for nobody).

Written to ``reliability.md`` and ``reliability.json``; docs/RELIABILITY.md quotes them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common
from bench._common import environment_section, fmt, md_table
from bench.dispatcher import Client, free_port, pit_site_file, request_bytes

log = logging.getLogger("bench.reliability")

PARTS = ("restart", "failover", "split", "overload")
START_S = 120.0
SHIFT_WALL_S = 400.0
PAYLOAD_T = 220.0


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, all its threads (``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pitdispatch() -> list[str]:
    script = Path(sys.executable).with_name("pitdispatch")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "dispatcher.cli"]


class Child:
    """A ``pitdispatch`` child; ``serving`` seen on its stdout sets :attr:`serving_at`."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PITDISPATCH_")}
        env["PITDISPATCH_DATA_DIR"] = str(log_path.with_suffix(".data"))
        self.log_path = log_path
        with log_path.open("w") as err:
            self.proc = subprocess.Popen([*pitdispatch(), *args], stdout=subprocess.PIPE,
                                         stderr=err, stdin=subprocess.DEVNULL, text=True,
                                         env=env)
        self.serving = threading.Event()
        self.serving_at = float("nan")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if "serving" in line and not self.serving.is_set():
                self.serving_at = time.monotonic()
                self.serving.set()

    def wait_serving(self) -> Child:
        if not self.serving.wait(START_S):
            raise RuntimeError(f"{self.proc.args!r} did not start: "
                               f"{self.log_path.read_text()[-2000:]}")
        return self

    def stop(self, sig: int = signal.SIGTERM) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)


class Watch:
    """Every task status and route on the bus, with its arrival time (``time.monotonic``)."""

    def __init__(self, bus: Any, keys: Any) -> None:
        from dispatcher.protocol import Route, TaskStatus, decode

        self.cond = threading.Condition()
        self.statuses: list[tuple[float, Any]] = []
        self.routes: list[tuple[float, Any]] = []

        def on_status(key: str, payload: bytes) -> None:
            with self.cond:
                self.statuses.append((time.monotonic(), decode(TaskStatus, payload)))
                self.cond.notify_all()

        def on_route(key: str, payload: bytes) -> None:
            with self.cond:
                self.routes.append((time.monotonic(), decode(Route, payload)))
                self.cond.notify_all()

        bus.subscribe(keys.task_status_all(), on_status)
        bus.subscribe(keys.truck_routes_all(), on_route)

    def done(self) -> dict[str, str]:
        with self.cond:
            return {s.task_id: s.header.sender for _, s in self.statuses if s.status == "done"}

    def wait(self, cond: Callable[[], bool], timeout: float) -> None:
        with self.cond:
            if not self.cond.wait_for(cond, timeout):
                raise RuntimeError("timed out waiting on the fleet")

    def overlaps(self) -> int:
        """Times a truck was given a task while another of its tasks was open."""
        holding: dict[str, str] = {}
        n = 0
        with self.cond:
            for _, s in self.statuses:
                if s.truck_id is not None and s.status in ("assigned", "in_progress"):
                    if holding.get(s.truck_id) not in (None, s.task_id):
                        n += 1
                    holding[s.truck_id] = s.task_id
                elif s.status in ("done", "failed") and s.truck_id is not None \
                        and holding.get(s.truck_id) == s.task_id:
                    del holding[s.truck_id]
        return n


def shift(tmp: Path, name: str, serves: list[list[str]], router: str,
          kill: int) -> dict[str, Any]:
    """Start ``serves``, a sim fleet; after 12 tasks done kill -9 ``serves[kill]``; for a
    single dispatcher start it again at once. Timings from the kill, and the outcome."""
    from dispatcher.protocol import Keys
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config

    keys = Keys("mine", "demo")
    children = [Child(a, tmp / f"{name}-serve{i}.log").wait_serving()
                for i, a in enumerate(serves)]
    out: dict[str, Any] = {}
    with ZenohBus(client_config([router], connect_timeout_s=START_S)) as bus:
        watch = Watch(bus, keys)
        sim = Child(["sim", "--connect", router, "--hours", "1", "--speedup", "60",
                     "--no-progress", "--out", str(tmp / f"{name}-out")], tmp / f"{name}-sim.log")
        watch.wait(lambda: len(watch.done()) >= 12, SHIFT_WALL_S)
        victim = children[kill]
        with watch.cond:  # the trucks the victim (d1) gave work, its tasks under way
            held = {s.truck_id for _, s in watch.statuses
                    if s.truck_id and s.header.sender == "d1"}
            had = {s.task_id for _, s in watch.statuses if s.header.sender == "d1"}
            n_routes, n_status = len(watch.routes), len(watch.statuses)
        t_kill = time.monotonic()
        victim.proc.kill()
        victim.proc.wait(60)
        again = None
        if len(serves) == 1:
            again = Child(serves[0], tmp / f"{name}-serve-again.log")
        if sim.proc.wait(SHIFT_WALL_S) != 0:
            raise RuntimeError(f"the sim failed: {(tmp / f'{name}-sim.log').read_text()[-2000:]}")
        with watch.cond:
            routes = watch.routes[n_routes:]
            statuses = watch.statuses[n_status:]
        if again is not None:
            out["serving_s"] = again.serving_at - t_kill
        survivor = "d2" if len(serves) > 1 else "d1"
        first_route = next((t for t, r in routes if r.header.sender == survivor
                            and r.truck_id in held), float("nan"))
        after = again.serving_at if again is not None else t_kill  # not the dead one's last
        first_done = next((t for t, s in statuses if s.status == "done" and t > after
                           and s.header.sender == survivor and s.task_id in had), float("nan"))
        out["first_route_s"] = first_route - t_kill
        out["first_done_s"] = first_done - t_kill
        report = json.loads((tmp / f"{name}-out" / "report.json").read_text())
        fleet = report["fleet"]
        last: dict[str, Any] = {}
        with watch.cond:
            for _, s in watch.statuses:
                if s.task_id.startswith("sim"):
                    last[s.task_id] = s
        done = {t for t, s in last.items() if s.status == "done"}
        under_way = {t for t, s in last.items()
                     if s.status in ("assigned", "in_progress") and s.truck_id}
        out.update(tasks_sent=len(last), tasks_done=len(done), under_way_at_end=len(under_way),
                   lost=len(set(last) - done - under_way), failed=fleet["failed_tasks"],
                   duplicates=watch.overlaps(), trips=fleet["trips"], tonnes=fleet["tonnes"],
                   tonnes_match=abs(fleet["tonnes"] - fleet["trips"] * PAYLOAD_T) < 1e-6)
        for c in [*children, *([again] if again else [])]:
            if c is not victim:
                c.stop()
    log.info("%s: %s", name, out)
    return out


def part_restart(tmp: Path, router: str) -> dict[str, Any]:
    return shift(tmp, "restart", [["serve", "--connect", router, "--dispatcher-id", "d1",
                                   "--data-dir", str(tmp / "restart-store")]], router, kill=0)


def part_failover(tmp: Path, router: str) -> dict[str, Any]:
    url = f"sqlite:///{tmp / 'failover.sqlite3'}"
    serves = [["serve", "--connect", router, "--store", url, "--dispatcher-id", d]
              for d in ("d1", "d2")]
    return shift(tmp, "failover", serves, router, kill=0)


def part_split(tmp: Path, router: str, n_requests: int = 600,
               window: int = 16) -> list[dict[str, Any]]:
    from dispatcher.site import builtin_site

    site = builtin_site("demo")
    free = np.argwhere(~np.asarray(site.terrain.blocked))
    out = []
    for n in (1, 2, 3):
        url = f"sqlite:///{tmp / f'split{n}.sqlite3'}"
        serves = [Child(["serve", "--connect", router, "--store", url, "--dispatcher-id",
                         f"d{i + 1}"], tmp / f"split{n}-d{i + 1}.log") for i in range(n)]
        for s in serves:
            s.wait_serving()
        rng = np.random.default_rng(n)
        pairs = [(free[i], free[j]) for i, j in rng.integers(len(free), size=(n_requests, 2))]
        payloads = [request_bytes(f"s{n}-{k}", (int(a[1]), int(a[0])), (int(b[1]), int(b[0])))
                    for k, (a, b) in enumerate(pairs)]
        with Client(router, "demo") as client:
            client.get(request_bytes(f"warm-{n}", "park", "crusher"))
            replies: list[int] = []
            t0 = time.perf_counter()
            for start in range(0, n_requests, window):
                handlers = [client.issue(p) for p in payloads[start:start + window]]
                for h in handlers:
                    replies.append(sum(1 for r in h if r.ok is not None or r.err is not None))
            wall = time.perf_counter() - t0
        for s in serves:
            s.stop()
        row = {"dispatchers": n, "requests": n_requests, "wall_s": wall,
               "per_s": n_requests / wall,
               "replies": {str(k): replies.count(k) for k in sorted(set(replies))}}
        log.info("split: %s", row)
        out.append(row)
    return out


def part_overload(tmp: Path, router: str, n: int = 1024, timeout_s: float = 8.0,
                  seed: int = 0) -> dict[str, Any]:
    from dispatcher.protocol import Error, Point, RouteRequest, decode, encode

    site_path = pit_site_file(tmp, 2000, 4.0, seed)
    server = Child(["serve", "--connect", router, "--site", str(site_path), "--data-dir",
                    str(tmp / "overload-store")], tmp / "overload-serve.log").wait_serving()
    rng = np.random.default_rng(seed)
    cells = rng.integers(50, 1950, size=(n, 4))
    payloads = [encode(RouteRequest(request_id=f"o{k}", start=Point(cell=(int(a), int(b))),
                                    goal=Point(cell=(int(c), int(d))), timeout_s=timeout_s))
                for k, (a, b, c, d) in enumerate(cells)]
    counts: dict[str, int] = {}
    late = 0
    e2e: list[float] = []
    with Client(router, "pit2000") as client:
        client.get(request_bytes("warm", (100, 100), (120, 120)))
        lock = threading.Lock()

        def one(p: bytes) -> None:
            nonlocal late
            kind, data, ms = client.timed_get(p)  # zenoh gives up at 10 s: "no reply"
            try:
                code = kind if kind != "err" else decode(Error, data).code.value
            except ValueError:
                code = "no reply"
            with lock:
                counts[code] = counts.get(code, 0) + 1
                e2e.append(ms)
                late += ms > timeout_s * 1e3 + 250  # a reply after its deadline (+ 250 ms slack)

        threads = [threading.Thread(target=one, args=(p,)) for p in payloads]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout_s * 4)
    cpu0 = cpu_s(server.proc.pid)
    time.sleep(20.0)  # the measurement itself: CPU spent for nobody after the burst
    cpu_after = cpu_s(server.proc.pid) - cpu0
    server.stop()
    out = {"requests": n, "timeout_s": timeout_s, "answers": counts, "late": late,
           "e2e_ms_max": max(e2e), "cpu_s_in_20_s_after": cpu_after}
    log.info("overload: %s", out)
    return out


def write_report(res: dict[str, Any], path: Path) -> None:
    r = res["results"]
    lines = ["# Reliability figures", "",
             f"Command: `{res['settings']['command']}`. Generated by `bench/reliability.py`; "
             "raw numbers in `reliability.json`. See the module docstring for the method.", "",
             *environment_section(res["env"])]
    shifts = [(k, r[k]) for k in ("restart", "failover") if k in r]
    if shifts:
        lines += ["## (a) restart and (b) failover: kill -9 mid-shift", "",
                  md_table(["case", "serving again (s)", "first route (s)", "first done (s)",
                            "tasks sent", "done", "under way at the end", "lost", "failed",
                            "duplicates", "tonnes = trips x 220"],
                           [[k, fmt(v.get("serving_s"), ".1f"), fmt(v["first_route_s"], ".1f"),
                             fmt(v["first_done_s"], ".1f"), v["tasks_sent"], v["tasks_done"],
                             v["under_way_at_end"], v["lost"], v["failed"], v["duplicates"],
                             "yes" if v["tonnes_match"] else "**no**"] for k, v in shifts]),
                  "", "Times are seconds from the kill, as the watcher saw them. Restart: the "
                  "same command started at once; first route: to a truck the killed process "
                  "had given work. Failover: the survivor's first route to a truck of the dead "
                  "one's (its leases expire 5 s after its last renewal). Lost: a task the "
                  "fleet sent whose last status is neither done nor under way on a truck (the "
                  "shift ends with one task under way per truck).", ""]
    if "split" in r:
        lines += ["## (c) route requests with 1, 2, 3 dispatchers on one store", "",
                  md_table(["dispatchers", "requests", "wall (s)", "requests/s",
                            "replies per request"],
                           [[x["dispatchers"], x["requests"], fmt(x["wall_s"], ".1f"),
                             fmt(x["per_s"], ".0f"),
                             ", ".join(f"{k}: {v}" for k, v in x["replies"].items())]
                            for x in r["split"]]), "",
                  f"Uncached requests, 16 in flight, on {res['env'].get('nproc')} cores: the "
                  "dispatchers share the cores, so the rate shows the split, not a scale-out.",
                  ""]
    if "overload" in r:
        o = r["overload"]
        lines += ["## (d) overload: 1,024 uncached requests at once on a 2000 x 2000 pit", "",
                  md_table(["answer", "count"], sorted(o["answers"].items())), "",
                  f"- answered after their {o['timeout_s']:g} s deadline: {o['late']} "
                  f"(the slowest answer: {o['e2e_ms_max'] / 1e3:.1f} s);",
                  f"- server CPU in the 20 s after the last answer: "
                  f"{o['cpu_s_in_20_s_after']:.2f} s.", ""]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default=",".join(PARTS), help=f"of {', '.join(PARTS)}")
    ap.add_argument("--out", type=Path, default=_common.REPO / "bench" / "results")
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    for p in parts:
        if p not in PARTS:
            ap.error(f"--parts: {p!r} is not one of {', '.join(PARTS)}")
    from dispatcher.transport.zenoh_bus import ZenohBus, router_config

    env = _common.environment()
    _common.print_environment(env)
    results: dict[str, Any] = {}
    runs: dict[str, Callable[[Path, str], Any]] = {
        "restart": part_restart, "failover": part_failover, "split": part_split,
        "overload": part_overload}
    with tempfile.TemporaryDirectory(prefix="bench_reliability_") as d:
        router = f"tcp/127.0.0.1:{free_port()}"
        with ZenohBus(router_config([router])):
            for p in parts:
                log.info("== %s", p)
                results[p] = runs[p](Path(d), router)
    res = {"env": env, "results": results, "settings": {"command": " ".join(
        [".venv/bin/python", "-m", "bench.reliability",
         *(sys.argv[1:] if argv is None else argv)])}}
    return _common.write_results(res, args.out, "reliability", write_report)


if __name__ == "__main__":
    sys.exit(main())
