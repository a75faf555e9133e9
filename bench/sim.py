"""Fleet simulation benchmark: wall time of a 100-truck, 12-hour shift on the demo site.

    .venv/bin/python -m bench.sim [--quick] [--reps N] [--out bench/results]
                                  [--openmines-python /tmp/om_venv/bin/python]

In one run, the same shift (the demo pit, 100 trucks starting at ``park``, the
default shift plan: three shovels, 180 s loads, 60 s dumps, seed 1) is simulated

(a) in process: the dispatcher itself on an in-memory bus
    (``dispatcher.server.in_process``), with :class:`fleet_sim.link.BusLink`; and
(b) through a real ``pitdispatch serve`` subprocess over Zenoh on loopback
    (``--listen tcp/127.0.0.1:<free port>``, multicast scouting off, a fresh
    server per run), with :class:`fleet_sim.link.BusLink` on a
    :class:`dispatcher.transport.zenoh_bus.ZenohBus` client session. The served site is a
    temporary site TOML naming the same 100 trucks (``[fleet] count = 100``).

Both run in virtual time; the sim waits for every dispatcher answer, so both
measure the round trips as well as the model. Trucks publish a TruckState on
every status change and, with periodic states, every ``state_period_s`` of sim
time: (b) uses 60 s (a dispatcher needs a truck's position when it plans its
next leg, which a status change publishes anyway); (a) publishes none between
status changes (the dispatcher is its only listener).
The numbers of simpy events, messages, trips and tonnes come from an untimed
twin of each (a) run (the model is deterministic: same seed, same run).

openmines (published: 71 trucks x 240 min in about 0.3 s, no terrain routing)
is run side by side when ``--openmines-python`` names an interpreter that can
import it (installed in a throwaway venv, never in this repo's), on a
synthetic config written here (3 loading sites, 2 dumps, road distances in km);
otherwise its published figure is quoted. It writes ``sim.md`` and
``sim.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench import _common
from bench._common import environment_section, fmt, md_table, median

log = logging.getLogger("bench.sim")

_BENCH_DIR = Path(__file__).resolve().parent
TRUCKS = 100
HOURS = 12.0
SEED = 1
STATE_PERIOD_S = 60.0
DEFAULT_PERIOD_S = 5.0
TARGET_INPROCESS_S = 2.0
OPENMINES_PUBLISHED = {"trucks": 71, "minutes": 240, "wall_s": 0.3}


# --------------------------------------------------------------------------- the site
def site_toml(trucks: int, state_period_s: float) -> str:
    return textwrap.dedent(f"""\
        name = "demo"
        [terrain]
        builtin = "demo"
        [fleet]
        count = {trucks}
        start = "park"
        payload_t = 220.0
        [shift]
        state_period_s = {state_period_s}
        """)


def load_bench_site(tmp: Path, trucks: int, state_period_s: float) -> tuple[Any, Path]:
    from dispatcher.site import load_site

    path = tmp / f"demo_{trucks}_trucks_{state_period_s:g}s.toml"
    path.write_text(site_toml(trucks, state_period_s))
    return load_site(path), path


# --------------------------------------------------------------------------- (a)
def _plan(site: Any) -> Any:
    from fleet_sim.config import ShiftPlan

    return ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))


def run_inprocess(site: Any, hours: float, *, count: bool = False) -> dict[str, Any]:
    """One shift against the dispatcher itself on an in-memory bus (``in_process``).

    Timed from the simulation's construction to its end (the dispatcher is
    started before, as a server is before (b)).
    """
    from dispatcher.protocol import Keys
    from dispatcher.server import in_process
    from fleet_sim.config import trucks_from_site
    from fleet_sim.link import BusLink
    from fleet_sim.model import Simulation

    counts = {"events": 0, "states": 0, "trips": 0, "tasks": 0}
    with in_process(site) as bus:
        link = BusLink(bus, Keys("mine", site.name), periodic_states=False)
        if count:
            ps, pt, st = link.publish_state, link.publish_trip, link.send_task

            def state(s: Any) -> None:
                counts["states"] += 1
                ps(s)

            def trip(t: Any) -> None:
                counts["trips"] += 1
                pt(t)

            def task(t: Any) -> None:
                counts["tasks"] += 1
                st(t)

            link.publish_state, link.publish_trip, link.send_task = (  # type: ignore[method-assign]
                state, trip, task)
        t0 = time.perf_counter()
        sim = Simulation(trucks_from_site(site), _plan(site), link, seed=SEED, run_id="bench")

        def tick(_: float) -> None:
            counts["events"] += 1

        res = sim.run(hours * 3600, progress=tick if count else None)
        wall = time.perf_counter() - t0
    out: dict[str, Any] = {"wall_s": wall, "report": res.report()}
    if count:
        out["counts"] = counts
    return out


# --------------------------------------------------------------------------- (b)
def run_served(site: Any, site_path: Path, hours: float, tmp: Path, workers: int
               ) -> dict[str, Any]:
    from bench.dispatcher import Server
    from dispatcher.protocol import Keys
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config
    from fleet_sim.config import trucks_from_site
    from fleet_sim.link import BusLink
    from fleet_sim.model import Simulation

    with Server(str(site_path), workers, tmp) as server:
        with ZenohBus(client_config([server.endpoint])) as bus:
            link = BusLink(bus, Keys("mine", site.name))
            dispatcher_id = link.wait_for_dispatcher(30.0)
            t0 = time.perf_counter()
            sim = Simulation(trucks_from_site(site), _plan(site), link, seed=SEED,
                             run_id=f"bench{int(time.time())}", reply_timeout_s=60.0)
            res = sim.run(hours * 3600)
            wall = time.perf_counter() - t0
        summary = server.summary()
    summary["endpoint"] = server.endpoint
    return {"wall_s": wall, "dispatcher": dispatcher_id, "server": summary,
            "report": res.report()}


# --------------------------------------------------------------------------- openmines
OPENMINES_RUNNER = """\
import sys, time
from openmines.src.cli.run import run_dispatch_sim
from openmines.src.dispatch_algorithms.naive_dispatcher import NaiveDispatcher
t0 = time.perf_counter()
ticks = run_dispatch_sim(NaiveDispatcher(), sys.argv[1])
print("BENCH_WALL_S", time.perf_counter() - t0, flush=True)
"""


def openmines_config(trucks: int, minutes: int) -> dict[str, Any]:
    """A synthetic openmines config: 3 loading sites (1 shovel each), 2 dumps, km roads."""
    return {
        "mine": {"name": "bench"}, "dispatcher": {"type": ["NaiveDispatcher"]},
        "charging_site": {"name": "charging", "position": [0, 0], "trucks": [
            {"type": "truck", "capacity": 60, "speed": 25, "count": trucks}]},
        "load_sites": [{"name": f"load{i}", "position": [i, 1], "shovels": [
            {"name": f"shovel{i}", "tons": 20, "cycle_time": 1, "position_offset": [0, 0.05]}],
            "parkinglot": {"position_offset": [0.1, 0], "name": f"lot{i}"}} for i in range(3)],
        "dump_sites": [{"name": f"dump{i}", "position": [i, -1], "dumpers": [
            {"count": 1, "cycle_time": 1, "position_offset": [0, 0.05]}],
            "parkinglot": {"position_offset": [0.1, 0], "name": f"dlot{i}"}} for i in range(2)],
        "road": {"l2d_road_matrix": [[3, 4], [3.5, 3], [4, 3.5]],
                 "d2l_road_matrix": [[3, 3.5, 4], [4, 3, 3.5]],
                 "charging_to_load_road_matrix": [2, 2.5, 3], "road_event_params": {}},
        "sim_time": minutes}


def run_openmines(python: str, trucks: int, minutes: int, tmp: Path) -> dict[str, Any]:
    work = tmp / f"openmines_{trucks}_{minutes}"
    work.mkdir(exist_ok=True)
    (work / "cfg.json").write_text(json.dumps(openmines_config(trucks, minutes)))
    (work / "runner.py").write_text(OPENMINES_RUNNER)
    t0 = time.perf_counter()
    done = subprocess.run([python, "runner.py", "cfg.json"], cwd=work, capture_output=True,
                          text=True, timeout=600)
    outer = time.perf_counter() - t0
    walls = [float(line.split()[1]) for line in done.stdout.splitlines()
             if line.startswith("BENCH_WALL_S")]
    tons = [line for line in done.stdout.splitlines() if "summary:" in line]
    if done.returncode != 0 or not walls:
        return {"ran": False, "error": (done.stderr or done.stdout)[-1500:]}
    return {"ran": True, "trucks": trucks, "minutes": minutes, "wall_s": walls[0],
            "process_wall_s": outer, "summary_line": tons[-1] if tons else None}


# --------------------------------------------------------------------------- report
def _fleet_line(rep: dict[str, Any]) -> dict[str, Any]:
    f = rep["fleet"]
    return {k: f[k] for k in ("trips", "legs", "tonnes", "tonnes_per_hour", "eta_error_pct",
                              "match_factor", "utilisation_pct", "shovel_hang_s",
                              "failed_tasks")} | {"cycle_mean_s": f["cycle"]["mean_s"]}


def write_report(res: dict[str, Any], path: Path) -> None:
    s = res["settings"]
    L = ["# Fleet simulation benchmark", "",
         f"Command: `{s['command']}`. {s['trucks']} trucks, {s['hours']:g} h shift on the demo "
         f"site (seed {SEED}), virtual time. Generated by `bench/sim.py`; raw numbers in "
         f"`sim.json`.", ""]
    L += environment_section(res["env"])
    L += ["## Wall time of one shift", ""]
    rows = []
    for r in res["runs"]:
        c = r.get("counts") or {}
        f = r["fleet"]
        rows.append([r["label"], fmt(r["state_period_s"], "g"),
                     fmt(r["wall_median_s"], ".2f"),
                     " / ".join(f"{w:.2f}" for w in r["walls_s"]),
                     fmt(c.get("events"), ","), fmt(c.get("states"), ","),
                     fmt(f["trips"], ","), fmt(f["legs"], ","), fmt(f["tonnes"], ",.0f"),
                     fmt(f["eta_error_pct"], ".2g")])
    L.append(md_table(["run", "state period s", "wall s (median)", "runs", "simpy events",
                       "TruckStates", "trips (loads)", "legs", "tonnes", "eta error %"], rows))
    L.append("")
    om = res.get("openmines") or []
    if om:
        L += ["## openmines, side by side", ""]
        L.append(md_table(["config", "trucks", "sim minutes", "wall s (in process)",
                           "process wall s", "its summary"],
                          [["synthetic (bench/sim.py)", o["trucks"], o["minutes"],
                            fmt(o["wall_s"], ".2f"), fmt(o["process_wall_s"], ".2f"),
                            o.get("summary_line") or "—"] for o in om if o.get("ran")]))
        L.append("")
        failed = [o for o in om if not o.get("ran")]
        if failed:
            L.append(f"openmines failed to run: `{failed[0]['error'][-300:]}`")
            L.append("")
    L += ["## Notes", ""]
    L += [f"- {n}" for n in res["notes"]]
    L += ["", "## Targets", ""]
    L.append(md_table(["target", "measured", "holds"],
                      [[t["target"], t["measured"], t["holds"]] for t in res["targets"]]))
    L.append("")
    path.write_text("\n".join(L))


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 1 h shift, one repetition; writes bench/results/quick")
    ap.add_argument("--reps", type=int, default=None, help="timed in-process runs (default 3)")
    ap.add_argument("--out", type=Path, default=None, help="output directory")
    ap.add_argument("--workers", type=int, default=0,
                    help="planning workers of the server (default 0: threads, as serve)")
    ap.add_argument("--no-served", action="store_true", help="skip (b), the served run")
    ap.add_argument("--openmines-python", default=os.environ.get("OPENMINES_PYTHON"),
                    help="an interpreter that imports openmines (a throwaway venv); "
                         "default $OPENMINES_PYTHON; unset: quote the published figure")
    a = ap.parse_args(argv)
    a.reps = a.reps or (1 if a.quick else 3)
    a.hours = 1.0 if a.quick else HOURS
    a.out = a.out or (_BENCH_DIR / "results" / ("quick" if a.quick else ""))
    return a


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("fleet_sim").setLevel(logging.WARNING)
    args = parse_args(argv)
    t_start = time.perf_counter()
    env = _common.environment()
    for dist in ("simpy", "pydantic", "eclipse-zenoh"):
        try:
            env[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            env[dist] = "not installed"
    _common.print_environment(env)
    res: dict[str, Any] = {"env": env, "runs": [], "openmines": []}
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as d:
        tmp = Path(d)
        # warm-up: numba kernels compiled, the demo terrain's move graph built
        warm, _ = load_bench_site(tmp, 2, STATE_PERIOD_S)
        run_inprocess(warm, 0.5)
        site, _ = load_bench_site(tmp, TRUCKS, DEFAULT_PERIOD_S)
        walls = []
        for i in range(args.reps):
            r = run_inprocess(site, args.hours)
            walls.append(r["wall_s"])
            log.info("(a) in process, run %d: %.2f s", i + 1, r["wall_s"])
        twin = run_inprocess(site, args.hours, count=True)
        assert twin["report"] == r["report"], "the counting twin differs"
        res["runs"].append({"label": "(a) in process: the dispatcher on an in-memory bus",
                            "state_period_s": DEFAULT_PERIOD_S, "walls_s": walls,
                            "wall_median_s": median(walls), "counts": twin["counts"],
                            "fleet": _fleet_line(r["report"]), "report": r["report"]})
        if not args.no_served:
            site, path = load_bench_site(tmp, TRUCKS, STATE_PERIOD_S)
            b = run_served(site, path, args.hours, tmp, args.workers)
            log.info("(b) served over Zenoh: %.2f s", b["wall_s"])
            a_rep = res["runs"][0]["report"]  # reports do not depend on the state period
            pool = (f"{args.workers} worker process{'es' if args.workers > 1 else ''}"
                    if args.workers else "planning threads")
            res["runs"].append({"label": f"(b) pitdispatch serve over Zenoh ({pool})",
                                "state_period_s": STATE_PERIOD_S,
                                "walls_s": [b["wall_s"]], "wall_median_s": b["wall_s"],
                                "counts": None,  # its states go over the bus
                                "fleet": _fleet_line(b["report"]), "report": b["report"],
                                "server": b["server"], "dispatcher": b["dispatcher"],
                                "same_report_as_a": b["report"] == a_rep})
        if args.openmines_python:
            for trucks, minutes in ((OPENMINES_PUBLISHED["trucks"],
                                     OPENMINES_PUBLISHED["minutes"]),
                                    (TRUCKS, int(args.hours * 60))):
                o = run_openmines(args.openmines_python, trucks, minutes, tmp)
                log.info("openmines %d trucks x %d min: %s", trucks, minutes,
                         f"{o['wall_s']:.2f} s" if o.get("ran") else "failed")
                res["openmines"].append(o)
    a = res["runs"][0]
    notes = [
        f"(a) and (b) simulate the same shift: {a['fleet']['trips']} loads, "
        f"{a['fleet']['tonnes']:,.0f} t, match factor {fmt(a['fleet']['match_factor'], '.2f')} "
        f"(100 trucks on 3 shovels is heavily over-trucked: the shovels set the pace, "
        f"most truck time is queueing; utilisation {a['fleet']['utilisation_pct']:.1f} %).",
        "(a) runs the dispatcher itself (`dispatcher.server.in_process`: the service, a "
        "thread pool, the in-memory bus) with `fleet_sim.link.BusLink`; every task, state, "
        "trip, status and route is a protocol message, encoded and decoded. Its route "
        "cache and in-flight coalescing plan each distinct leg once; the wall time "
        "includes that planning (kernels warmed first by a 2-truck, 0.5 h run).",
        "simpy events and TruckStates are counted in an untimed twin of each (a) run "
        "(a progress callback per event); its report is asserted equal to the timed run's.",
        f"TruckStates: one per truck on every status change, plus, on a bus, one per truck "
        f"every state period; at the default {DEFAULT_PERIOD_S:g} s that is "
        f"{TRUCKS * args.hours * 3600 / DEFAULT_PERIOD_S:,.0f} periodic states, each a "
        f"validated pydantic message built from the truck's interpolated position. In "
        f"process the dispatcher is the only listener and reads states on status changes "
        f"only, so (a) publishes none of them (`BusLink(periodic_states=False)`); reports "
        f"are identical either way (asserted in tests/fleet_sim/test_in_process.py). (b) "
        f"uses a {STATE_PERIOD_S:g} s period: 864,000 states over Zenoh would time the "
        f"bus, not the simulation.",
    ]
    served = [r for r in res["runs"] if r["label"].startswith("(b)")]
    if served:
        notes.append(f"(b) report identical to (a)'s: {served[0]['same_report_as_a']} "
                     f"(same seed, same routes: one physics and one planner). The sim waits "
                     f"for every answer (routes, `done`), so (b) is bound by round trips "
                     f"over Zenoh and the dispatcher's handling of every message.")
    if not res["openmines"]:
        notes.append(f"openmines was not run (no --openmines-python); its published figure: "
                     f"{OPENMINES_PUBLISHED['trucks']} trucks x "
                     f"{OPENMINES_PUBLISHED['minutes']} min in about "
                     f"{OPENMINES_PUBLISHED['wall_s']} s, without terrain routing.")
    else:
        notes.append(f"openmines 0.2.0 ran in a throwaway venv ({args.openmines_python}) on "
                     f"a synthetic config (road distances, no terrain); its wall time "
                     f"includes its own logging (stdout captured). Published figure: "
                     f"{OPENMINES_PUBLISHED['trucks']} trucks x "
                     f"{OPENMINES_PUBLISHED['minutes']} min in about "
                     f"{OPENMINES_PUBLISHED['wall_s']} s.")
    res["notes"] = notes
    head = a["wall_median_s"]
    res["targets"] = [{"target": f"(a) {TRUCKS} trucks x {args.hours:g} h in process <= "
                                 f"{TARGET_INPROCESS_S:g} s",
                       "measured": f"{head:.2f} s",
                       "holds": "yes" if head <= TARGET_INPROCESS_S else "**no**"}]
    res["settings"] = {"quick": args.quick, "reps": args.reps, "trucks": TRUCKS,
                       "hours": args.hours, "seed": SEED, "workers": args.workers,
                       "state_period_s": STATE_PERIOD_S,
                       "command": " ".join([".venv/bin/python", "-m", "bench.sim",
                                            *(sys.argv[1:] if argv is None else argv)]),
                       "wall_s": time.perf_counter() - t_start}
    for r in res["runs"]:
        r.pop("report")
    return _common.write_results(res, args.out, "sim", write_report)


if __name__ == "__main__":
    sys.exit(main())
