"""Traffic benchmark (issue 15): shifts with and without clearances, side by side in one run.

    .venv/bin/python -m bench.traffic [--quick] [--out bench/results]

Every shift runs in process (``dispatcher.server.in_process``: the dispatcher and
its traffic desk on an in-memory bus), in virtual time, seed 1, the site's
default shift plan, with a trace sampled each second (for the report's
``min_gap_m`` and ``opposing_single_lane``). Measured:

1. the demo (two-lane roads) with ``[traffic]`` beside the same shift without
   (``--no-traffic``): tonnes per hour, ETA error per leg (p50 / p95 / max),
   waits at clearance ends, the smallest gap on a lane, wall time;
2. the productivity curve: tonnes per hour against fleet size on the demo, with
   and without traffic;
3. the stress site ``demo-single-ramp`` (the spiral ramp one lane, used both
   ways) at several fleet sizes: every rule's KPI, deadlocks;
4. the large built-in site ``pit`` (2 km, 6 shovels, crusher, two dumps) with 50
   trucks, with and without traffic, and where its trucks waited;
5. the issue's speed target: 100 trucks x 12 h with traffic (no trace), beside
   the same shift without traffic, wall times as measured.

``--quick``: shorter shifts and fewer fleet sizes, into ``bench/results/quick``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench import _common
from bench._common import fmt, md_table

SEED = 1


def add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--hours", type=float, default=None,
                    help="shift length of sections 1-3 (default 2; 0.5 with --quick)")


def settle_args(a: argparse.Namespace) -> None:
    a.hours = a.hours or (0.5 if a.quick else 2.0)
    a.fleets = (4, 12) if a.quick else (4, 8, 12, 16, 20, 24)
    a.stress_fleets = (4,) if a.quick else (6, 12, 20)
    a.speed_trucks, a.speed_hours = (20, 0.25) if a.quick else (100, 12.0)
    a.large_trucks = 20 if a.quick else 50


def shift(site: Any, trucks: int, hours: float, *, traffic: bool, trace: bool = True
          ) -> dict[str, Any]:
    """One shift of ``trucks`` trucks; its report's fleet and traffic KPIs and wall time
    (with traffic and ``trace``, a trace each second for the gap and single-lane KPIs)."""
    from dispatcher.protocol import Keys
    from dispatcher.server import in_process
    from dispatcher.site import TruckSpec
    from fleet_sim.config import ShiftPlan, trucks_from_site
    from fleet_sim.link import BusLink
    from fleet_sim.model import Simulation

    spec = site.fleet[0]
    site = dataclasses.replace(
        site, fleet=tuple(TruckSpec(f"truck-{i}", spec.start, spec.payload_t, spec.profile)
                          for i in range(1, trucks + 1)),
        traffic=site.traffic if traffic else None)
    plan = ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))
    with in_process(site) as bus:
        link = BusLink(bus, Keys("mine", site.name), periodic_states=False)
        t0 = time.perf_counter()
        res = Simulation(trucks_from_site(site), plan, link, seed=SEED, run_id="bench",
                         traffic=traffic, trace_period_s=1.0 if traffic and trace else None
                         ).run(hours * 3600)
        wall = time.perf_counter() - t0
    rep = res.report()
    return {"trucks": trucks, "hours": hours, "traffic": traffic, "wall_s": wall,
            "tonnes_per_hour": rep["fleet"]["tonnes_per_hour"], "trips": rep["fleet"]["trips"],
            "eta_error_pct_mean": rep["fleet"]["eta_error_pct"],
            "kpi": rep.get("traffic")}


def run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    from dispatcher.site import builtin_site, stress_site
    from dispatcher.traffic import TrafficRules

    demo = dataclasses.replace(builtin_site("demo"), traffic=TrafficRules())
    stress = stress_site()
    out: dict[str, Any] = {"hours": args.hours, "seed": SEED}
    out["side_by_side"] = [shift(demo, 12, args.hours, traffic=t) for t in (False, True)]
    out["curve"] = [shift(demo, n, args.hours, traffic=t)
                    for n in args.fleets for t in (False, True)]
    out["stress"] = [shift(stress, n, args.hours, traffic=True) for n in args.stress_fleets]
    pit = dataclasses.replace(builtin_site("pit"), traffic=TrafficRules())
    out["large"] = [shift(pit, args.large_trucks, args.hours, traffic=t) for t in (False, True)]
    out["speed"] = [shift(demo, args.speed_trucks, args.speed_hours, traffic=t, trace=False)
                    for t in (False, True)]
    return out


def _eta(kpi: dict[str, Any] | None) -> str:
    e = (kpi or {}).get("eta_error_pct")
    return "—" if not e else f"{e['p50']:.1f} / {e['p95']:.1f} / {e['max']:.1f}"


def _side_row(r: dict[str, Any], *, rules: bool = False) -> list[Any]:
    """A shift's row of a with-and-without table (``rules``: with the rule KPIs too)."""
    kpi = r["kpi"] or {}
    row = [("with" if r["traffic"] else "without"), r["trucks"], r["hours"],
           fmt(r["tonnes_per_hour"], ".0f"), r["trips"], _eta(r["kpi"]),
           fmt(kpi.get("clearance_wait_s_total"), ".0f"), fmt(kpi.get("min_gap_m"), ".1f")]
    if rules:
        row += [kpi.get("opposing_single_lane", "—"), kpi.get("deadlocks", "—")]
    return [*row, fmt(r["wall_s"], ".2f")]


def section(res: dict[str, Any]) -> list[str]:
    L = ["## Traffic (bench/traffic.py)", "",
         f"In process, virtual time, seed {res['seed']}, the default shift plan, a trace each "
         "second with traffic. *ETA error*: (travel - planned ETA) / planned ETA per leg "
         "not re-planned, p50 / p95 / max in %; *waits*: sim seconds trucks stood at the "
         "end of a clearance, all trucks; *min gap*: the smallest distance between two "
         "trucks on one lane heading the same way (the product's own reading of its trace; "
         "the tests check it with their own geometry).", ""]
    rows = [_side_row(r) for r in res["side_by_side"]]
    L += ["### The demo with and without traffic", "",
          md_table(["traffic", "trucks", "hours", "t/h", "trips", "ETA error %", "waits s",
                    "min gap m", "wall s"], rows), ""]
    by = {(r["trucks"], r["traffic"]): r for r in res["curve"]}
    fleets = sorted({r["trucks"] for r in res["curve"]})
    rows = []
    prev: dict[bool, float] = {}
    for n in fleets:
        row: list[Any] = [n]
        for t in (False, True):
            tph = by[(n, t)]["tonnes_per_hour"]
            gain = (tph - prev[t]) if t in prev else None
            prev[t] = tph
            row += [fmt(tph, ".0f"), fmt(gain, "+.0f")]
        rows.append(row)
    L += ["### Productivity curve (demo)", "",
          "Tonnes per hour against fleet size, and the gain over the previous size: where "
          "it falls to about zero, another truck stops paying.", "",
          md_table(["trucks", "t/h without", "gain", "t/h with traffic", "gain"], rows), ""]
    rows = [[r["trucks"], r["hours"], fmt(r["tonnes_per_hour"], ".0f"), r["trips"],
             _eta(r["kpi"]), fmt(r["kpi"]["clearance_wait_s_total"], ".0f"),
             fmt(r["kpi"]["min_gap_m"], ".1f"), r["kpi"]["opposing_single_lane"],
             r["kpi"]["deadlocks"], fmt(r["wall_s"], ".2f")] for r in res["stress"]]
    L += ["### The stress site (demo-single-ramp)", "",
          md_table(["trucks", "hours", "t/h", "trips", "ETA error %", "waits s", "min gap m",
                    "opposing on a single lane", "deadlocks", "wall s"], rows), ""]
    rows = [_side_row(r, rules=True) for r in res["large"]]
    L += ["### The large site (`pit`: 2 km, 6 shovels, crusher, two dumps)", "",
          md_table(["traffic", "trucks", "hours", "t/h", "trips", "ETA error %", "waits s",
                    "min gap m", "opposing on a single lane", "deadlocks", "wall s"], rows),
          ""]
    waits = (res["large"][1]["kpi"] or {}).get("wait_by_segment") or {}
    top = sorted(waits.items(), key=lambda kv: -kv[1]["wait_s"])[:8]
    L += ["Where the trucks waited with traffic (the report's `wait_by_segment`, most first):",
          "", md_table(["segment or junction", "waits", "wait s", "p95 s", "max s"],
                       [[k, v["waits"], fmt(v["wait_s"], ".0f"), fmt(v["p95_s"], ".0f"),
                         fmt(v["max_s"], ".0f")] for k, v in top]), ""]
    off, on = res["speed"]
    met = on["hours"] >= 12 and on["trucks"] >= 100 and on["wall_s"] <= 5.0
    L += ["### Speed", "",
          f"The issue's target is 100 trucks x 12 h with traffic in <= 5 s. Measured (no "
          f"trace): {on['trucks']} trucks x {on['hours']:g} h, {fmt(on['wall_s'], '.1f')} s "
          f"with traffic ({fmt(on['tonnes_per_hour'], '.0f')} t/h), "
          f"{fmt(off['wall_s'], '.2f')} s without ({fmt(off['tonnes_per_hour'], '.0f')} t/h), "
          f"same run: **{'met' if met else 'not met'}**. Every report a driving truck makes "
          "(every 50 m and at each clearance end) is a round trip to the dispatcher's "
          "control thread that virtual time waits for.", ""]
    return L


def write_report(res: dict[str, Any], path: Path) -> None:
    _common.write_section_report(res, path, "Traffic benchmark", section(res["traffic"]))


def main(argv: Sequence[str] | None = None) -> int:
    return _common.section_main(argv, "traffic", __doc__, run=run, write_report=write_report,
                                add_args=add_args, settle_args=settle_args)


if __name__ == "__main__":
    sys.exit(main())
