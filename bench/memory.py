"""Dispatcher memory over many finished tasks: flat with retention and a byte-capped cache.

    .venv/bin/python -m bench.memory [--tasks N] [--out bench/results]

In one run, side by side: the dispatcher itself on an in-memory bus
(``dispatcher.server.in_process``, two planning threads, a SQLite task store
in a temporary directory) fed ``--tasks`` named haul tasks one after another
by a driver that plays 12 trucks over the bus (the task, its two routes, the
trip reports, the idle report, ``done``), each truck reporting idle at a
random free cell so that every task's first leg is a new route for the cache:

(a) the defaults: 1,000 finished tasks kept in memory, route cache 256 MB;
(b) nothing leaves memory: every finished task kept, no byte cap (the cache
    still holds 10,000 entries at most), as before issue 11.

Each configuration runs in a process of its own; its RSS (``VmRSS``) is
sampled every ``tasks / 20`` tasks. Written to ``memory.md`` and
``memory.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common
from bench._common import environment_section, fmt, md_table

log = logging.getLogger("bench.memory")

TRUCKS = 12
WAIT_S = 60.0
SEED = 1
CONFIGS = {"defaults": {"finished_tasks_kept": 1000, "cache_mb": 256.0},
           "unbounded": {"finished_tasks_kept": 10**9, "cache_mb": 1e9}}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run(config: str, tasks: int, tmp: Path) -> dict[str, Any]:
    """Drive ``tasks`` tasks through a dispatcher in process; RSS samples along the way."""
    from datetime import UTC, datetime

    from dispatcher.protocol import (
        HaulTask,
        Header,
        Keys,
        Point,
        Route,
        TaskStatus,
        TripReport,
        TruckState,
        decode,
        encode,
    )
    from dispatcher.server import in_process
    from dispatcher.site import builtin_site
    from dispatcher.store import open_store

    site = builtin_site("demo")
    t, keys = site.terrain, Keys("mine", site.name)
    rng = np.random.default_rng(SEED)
    free = np.argwhere(~np.asarray(t.blocked))  # (row, col) of every free cell
    places = sorted(t.locations)
    got: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    samples: list[dict[str, float]] = []
    seq = failed = 0

    def header(sender: str) -> Header:
        nonlocal seq
        seq += 1
        return Header(sender=sender, seq=seq, stamp=datetime.now(UTC))

    with open_store(tmp / config) as store, \
            in_process(site, store=store, **CONFIGS[config]) as bus:  # type: ignore[arg-type]
        bus.subscribe(keys.task_status_all(), lambda k, p: got.put((k, p)))
        bus.subscribe(f"{keys.root}/trucks/*/route", lambda k, p: got.put((k, p)))
        for i in range(TRUCKS):
            bus.token(keys.alive_truck(f"truck-{i + 1}"))
        t0 = time.perf_counter()
        for n in range(tasks):
            truck = f"truck-{n % TRUCKS + 1}"
            row, col = free[int(rng.integers(len(free)))]
            x, y, z = t.world(int(col), int(row))
            bus.put(keys.truck_state(truck), encode(TruckState(
                header=header(truck), truck_id=truck, x=x, y=y, z=z)))
            origin, dest = rng.choice(len(places), size=2, replace=False)
            task_id = f"m{n}"
            bus.put(keys.task(task_id), encode(HaulTask(
                task_id=task_id, origin=Point(location=places[origin]),
                destination=Point(location=places[dest]), truck_id=truck)))
            routes: list[Route] = []
            final = None
            deadline = time.monotonic() + WAIT_S
            while final is None and time.monotonic() < deadline:
                key, payload = got.get(timeout=WAIT_S)
                if key.endswith("/route"):
                    route = decode(Route, payload)
                    if route.task_id == task_id:
                        routes.append(route)
                    if len(routes) == 2:  # the truck drives both legs and dumps
                        for r in routes:
                            bus.put(keys.truck_trip(truck), encode(TripReport(
                                header=header(truck), truck_id=truck, route_id=r.route_id,
                                revision=r.revision, task_id=task_id, leg=r.leg,
                                loaded=r.leg == "haul", planned_eta_s=r.eta_s,
                                travel_time_s=r.eta_s, length_m=r.length_m)))
                        wx, wy, wz = routes[-1].waypoints[-1]
                        bus.put(keys.truck_state(truck), encode(TruckState(
                            header=header(truck), truck_id=truck, x=wx, y=wy, z=wz)))
                elif key.endswith("/status"):
                    status = decode(TaskStatus, payload)
                    if status.task_id == task_id and status.status in ("done", "failed"):
                        final = status
            if final is None or (final.status != "done" and (
                    final.error is None or final.error.code.value != "unreachable")):
                raise RuntimeError(f"task {task_id} did not finish: {final}")
            failed += final.status == "failed"  # a random cell walled in by grades: fine
            if (n + 1) % max(1, tasks // 20) == 0:
                samples.append({"tasks": n + 1, "rss_mb": rss_mb(),
                                "wall_s": time.perf_counter() - t0})
                log.info("%s: %d tasks, RSS %.0f MB, %.0f s", config, n + 1,
                         samples[-1]["rss_mb"], samples[-1]["wall_s"])
    return {"config": config, **CONFIGS[config], "tasks": tasks, "samples": samples,
            "unreachable": failed}


def write_report(res: dict[str, Any], path: Path) -> None:
    runs = {r["config"]: r for r in res["runs"]}
    lines = ["# Dispatcher memory over finished tasks", "",
             f"Command: `{res['settings']['command']}`. Generated by `bench/memory.py`; raw "
             f"numbers in `memory.json`. See the module docstring for the method.", "",
             *environment_section(res["env"]), "## RSS as tasks finish", ""]
    names = {"defaults": "(a) defaults", "unbounded": "(b) unbounded"}
    counts = [s["tasks"] for s in next(iter(runs.values()))["samples"]]
    rows = []
    for i, n in enumerate(counts):
        rows.append([f"{n:,}", *(fmt(runs[c]["samples"][i]["rss_mb"], ".0f") for c in runs)])
    lines += [md_table(["tasks done", *(f"{names[c]}: RSS MB" for c in runs)], rows), ""]
    for c, r in runs.items():
        s = r["samples"]
        half = s[len(s) // 2]
        growth = (s[-1]["rss_mb"] - half["rss_mb"]) / max(1, s[-1]["tasks"] - half["tasks"])
        lines.append(f"- {c}: {s[-1]['tasks']:,} tasks in {s[-1]['wall_s']:.0f} s; RSS "
                     f"{s[0]['rss_mb']:.0f} -> {s[-1]['rss_mb']:.0f} MB, "
                     f"{growth * 1024:.1f} KB a task over the second half "
                     f"({r.get('unreachable', 0)} tasks failed unreachable: their random "
                     f"start cell was walled in).")
    lines.append("")
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", type=int, default=6000, help="tasks per configuration")
    ap.add_argument("--out", type=Path, default=_common.REPO / "bench" / "results")
    ap.add_argument("--configs", default=",".join(CONFIGS),
                    help=f"comma-separated, of {', '.join(CONFIGS)} (default both; "
                         f"'unbounded' grows ~110 KB a task: keep it to a few thousand)")
    ap.add_argument("--one", choices=list(CONFIGS), help=argparse.SUPPRESS)  # a child's run
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as d:
        if args.one:  # in a process of its own: its RSS is its configuration's alone
            print(json.dumps(run(args.one, args.tasks, Path(d))))
            return 0
        env = _common.environment()
        _common.print_environment(env)
        runs = []
        for config in args.configs.split(","):
            if config not in CONFIGS:
                ap.error(f"--configs: {config!r} is not one of {', '.join(CONFIGS)}")
            child = subprocess.run([sys.executable, "-m", "bench.memory", "--one", config,
                                    "--tasks", str(args.tasks)], cwd=_common.REPO,
                                   capture_output=True, text=True, check=True,
                                   timeout=60 + args.tasks)
            runs.append(json.loads(child.stdout.strip().splitlines()[-1]))
    res = {"env": env, "runs": runs,
           "settings": {"tasks": args.tasks, "command": " ".join(
               [".venv/bin/python", "-m", "bench.memory", *(sys.argv[1:] if argv is None
                                                            else argv)])}}
    return _common.write_results(res, args.out, "memory", write_report)


if __name__ == "__main__":
    sys.exit(main())
