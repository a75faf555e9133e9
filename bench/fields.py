"""Distance-field benchmark: building the fields, reading routes out of them, landmark A*.

    .venv/bin/python -m bench.fields [--quick] [--reps N] [--out bench/results]

Also run as a section of ``bench.planner`` (its ``--no-fields`` leaves it out).
Maps: the built-in demo site, and the synthetic open pit
(:func:`planner.synthetic.build_open_pit`) of 2000 x 2000 cells of 1 m.
Measured in one run:

1. field builds: every field of the demo site, and of the pit's six named
   places for two profiles (the default truck, and one with a 12 % grade
   limit: loaded and empty trucks of one profile share a field, so two
   distinct profiles are what make 6 x 2 fields), on 2 threads;
2. read-out: every route between two named places of the pit (30 ordered
   pairs) read out of the goal's field with :func:`planner.fields.route_from_field`
   (``plan_ms``: the read-out and the route's metrics; wall time of
   :func:`planner.answer.answer` too), each checked against ``exact`` A*'s
   cost, and the floor-to-rim query and a few others side by side with the C
   reference A* (``../shared/reference/``) in the same run;
3. landmark A* (ALT, :mod:`planner.landmarks`) between random reachable cells
   of the pit with the six places' fields as landmarks, and with those and
   ``--landmarks`` more picked as the dispatcher picks them, against ``exact``
   on the same pairs: expansions and time, same costs;
4. the wire encoding of a read-out route (:func:`dispatcher.protocol.route_body.planned_part`),
   apart from planning.

``--quick`` uses a 500 x 500 pit and fewer repetitions and writes into
``bench/results/quick``.
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common
from bench._common import fmt, fmt_ms, md_table, median, time_calls
from dispatcher.protocol.route_body import planned_part
from dispatcher.site import builtin_site
from planner import PlanOptions, Terrain, VehicleProfile, move_graph, plan
from planner.answer import answer
from planner.fields import FieldSet, build_fields, field_bytes, route_from_field
from planner.landmarks import pick_landmarks, plan_with_landmarks
from planner.loaders import save_npz
from planner.synthetic import build_open_pit

log = logging.getLogger("bench.fields")

_BENCH_DIR = Path(__file__).resolve().parent
CREF = _BENCH_DIR.parent.parent / "shared" / "reference" / "astar_ref.py"
EXACT = PlanOptions(algorithm="exact")
REL_TOL = 1e-9

# Targets from issue 12, on the 2-core machine.
TARGET_READOUT_P50_MS = 1.0
TARGET_CREF_SPEEDUP = 100.0
TARGET_LANDMARK_RATIO = 0.2
TARGET_DEMO_BUILD_S = 1.0
TARGET_PIT_BUILD_S = 15.0
CREF_QUERIES = (("shovel-1", "crusher"), ("crusher", "shovel-1"), ("park", "shovel-2"),
                ("dump-1", "shovel-3"))


def _build(terrain: Terrain, profiles: Sequence[VehicleProfile], threads: int) -> dict[str, Any]:
    fields = FieldSet(terrain.version)

    def progress(n: int, total: int, f: Any) -> None:
        log.info("   field %d/%d: %s (%s) in %.0f ms", n, total, f.name, f.profile.name,
                 f.build_ms)

    report = build_fields(terrain, sorted(terrain.locations), profiles, threads=threads,
                          into=fields, progress=progress)
    return {"fields": len(report.built), "wall_s": report.wall_ms / 1e3,
            "field_ms": [f.build_ms for f in report.built],
            "mb": report.nbytes / 1e6, "mb_per_field": field_bytes(terrain) / 1e6,
            "bytes_per_cell": field_bytes(terrain) / (terrain.rows * terrain.cols),
            "threads": threads, "set": fields}


def bench_builds(terrain: Terrain, demo: Terrain, threads: int) -> dict[str, Any]:
    log.info("== field builds (%d threads)", threads)
    loaded = VehicleProfile()
    steep = VehicleProfile(name="small", grade_limit=0.12)
    out = {"demo": _build(demo, [loaded], threads),
           "pit_one_profile": _build(terrain, [loaded, loaded.empty()], threads),
           "pit_two_profiles": _build(terrain, [loaded, steep], threads)}
    return out


def bench_readout(terrain: Terrain, fields: FieldSet, reps: int) -> dict[str, Any]:
    log.info("== read-out of every route between named places")
    profile = VehicleProfile()
    places = sorted(terrain.locations)
    rows = []
    for a in places:
        for b in places:
            if a == b:
                continue
            f = fields.get(terrain.locations[b], profile)
            assert f is not None
            times, r = time_calls(lambda f=f, a=a: route_from_field(f, terrain, a, profile),
                                  reps)
            plan_ms = [route_from_field(f, terrain, a, profile).plan_ms for _ in range(reps)]
            wall, _ = time_calls(lambda a=a, b=b: answer(terrain, a, b, profile, EXACT,
                                                         fields=fields), reps)
            enc, _ = time_calls(lambda r=r: planned_part(r), reps)
            exact = plan(terrain, a, b, profile, EXACT)
            rows.append({"from": a, "to": b, "cells": len(r.path), "cost": r.cost,
                         "exact_cost": exact.cost, "exact_ms": exact.plan_ms,
                         "exact_nodes": exact.nodes_expanded,
                         "rel_diff": abs(r.cost - exact.cost) / exact.cost,
                         "plan_ms": median(plan_ms), "wall_ms": median(t * 1e3 for t in times),
                         "answer_ms": median(t * 1e3 for t in wall),
                         "encode_ms": median(t * 1e3 for t in enc)})
    return {"rows": rows, "plan_ms_p50": median(r["plan_ms"] for r in rows),
            "plan_ms_max": max(r["plan_ms"] for r in rows),
            "answer_ms_p50": median(r["answer_ms"] for r in rows),
            "encode_ms_p50": median(r["encode_ms"] for r in rows),
            "max_rel_diff": max(r["rel_diff"] for r in rows)}


def bench_cref(terrain: Terrain, fields: FieldSet, reps: int, tmp: Path,
               cref: Path) -> list[dict[str, Any]]:
    from bench.planner import run_cref

    log.info("== C reference on the same queries")
    profile = VehicleProfile()
    npz = tmp / "pit.npz"
    save_npz(terrain, npz)
    rows = []
    for a, b in CREF_QUERIES:
        f = fields.get(terrain.locations[b], profile)
        assert f is not None
        plan_ms = [route_from_field(f, terrain, a, profile).plan_ms for _ in range(reps + 1)][1:]
        r = route_from_field(f, terrain, a, profile)
        c = run_cref(npz, terrain.locations[a], terrain.locations[b], reps, profile, cref)
        row: dict[str, Any] = {"from": a, "to": b, "field_ms": median(plan_ms), "cost": r.cost}
        if "error" in c:
            row["error"] = c["error"]
        else:
            row.update(cref_ms=float(c["ms"]), cref_cost=float(c["cost"]),
                       cref_nodes=int(c["expansions"]),
                       speedup=float(c["ms"]) / median(plan_ms),
                       rel_diff=abs(r.cost - float(c["cost"])) / float(c["cost"]))
        rows.append(row)
    npz.unlink()
    return rows


def bench_landmarks(terrain: Terrain, fields: FieldSet, pairs: int, seed: int,
                    picked: int, threads: int) -> dict[str, Any]:
    """Landmark A* against exact on random pairs, with the places' fields as landmarks and
    with ``picked`` more, placed as the dispatcher places them (``[planner] landmarks``)."""
    log.info("== landmark A* against exact on %d random pairs", pairs)
    profile = VehicleProfile()
    graph = move_graph(terrain, profile.grade_limit, 8)
    main = graph.component[graph.index(*terrain.locations["crusher"])]
    rows_, cols_ = terrain.shape
    comp = np.asarray(graph.component).reshape(rows_ + 2, cols_ + 2)[1:-1, 1:-1]
    free = np.argwhere(comp == main)
    rng = random.Random(seed)
    places = fields.serving(profile)
    cells = pick_landmarks(terrain, profile, picked, seed_points=sorted(terrain.locations))
    extra = FieldSet(terrain.version)
    build_fields(terrain, cells, [profile], threads=threads, into=extra)
    sets = {"places": places, f"places + {picked} picked": places + extra.serving(profile)}
    pair_cells = []
    for _ in range(pairs):
        (r0, c0), (r1, c1) = free[rng.randrange(len(free))], free[rng.randrange(len(free))]
        pair_cells.append(((int(c0), int(r0)), (int(c1), int(r1))))
    exact = [plan(terrain, s, g, profile, EXACT) for s, g in pair_cells]
    out: dict[str, Any] = {"pairs": pairs, "picked": [list(c) for c in cells], "sets": {}}
    for name, landmarks in sets.items():
        rows = []
        for (s, g), ex in zip(pair_cells, exact, strict=True):
            lm = plan_with_landmarks(terrain, s, g, landmarks, profile)
            rows.append({"start": list(s), "goal": list(g), "exact_nodes": ex.nodes_expanded,
                         "exact_ms": ex.plan_ms, "landmark_nodes": lm.nodes_expanded,
                         "landmark_ms": lm.plan_ms,
                         "rel_diff": abs(lm.cost - ex.cost) / max(ex.cost, 1e-12)})
        ex_n = sum(r["exact_nodes"] for r in rows)
        lm_n = sum(r["landmark_nodes"] for r in rows)
        out["sets"][name] = {
            "rows": rows, "landmarks": len(landmarks), "exact_nodes": ex_n,
            "landmark_nodes": lm_n, "ratio": lm_n / ex_n if ex_n else None,
            "median_ratio": median(r["landmark_nodes"] / max(r["exact_nodes"], 1)
                                   for r in rows),
            "exact_ms": sum(r["exact_ms"] for r in rows),
            "landmark_ms": sum(r["landmark_ms"] for r in rows),
            "max_rel_diff": max(r["rel_diff"] for r in rows)}
    out["default"] = f"places + {picked} picked"
    return out


def run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Every measurement of this module (the ``fields`` section of a report)."""
    t0 = time.perf_counter()
    terrain = build_open_pit(args.fields_pit, 1.0, seed=args.seed).terrain
    demo = builtin_site("demo").terrain.replace()  # its own object: fields built here only
    move_graph(terrain, VehicleProfile().grade_limit, 8)
    move_graph(terrain, 0.12, 8)
    # compile and load the kernels before timing
    build_fields(demo, ["crusher"], [VehicleProfile()], into=FieldSet(demo.version))
    builds = bench_builds(terrain, demo, args.threads)
    fields = builds["pit_one_profile"].pop("set")
    for b in builds.values():
        b.pop("set", None)
    res = {"pit": args.fields_pit, "builds": builds,
           "readout": bench_readout(terrain, fields, args.reps),
           "cref": bench_cref(terrain, fields, args.reps, tmp, args.cref),
           "landmarks": bench_landmarks(terrain, fields, args.landmark_pairs, args.seed,
                                        args.landmarks, args.threads),
           "wall_s": time.perf_counter() - t0}
    res["targets"] = targets(res)
    return res


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []

    def add(target: str, measured: float | None, holds: bool, unit: str, note: str = "") -> None:
        out.append({"target": target, "measured": measured, "holds": holds, "unit": unit,
                    "notes": note})

    pit = f"{res['pit']}²"
    ro = res["readout"]
    add(f"read-out of a named-endpoint route at {pit}: p50 <= {TARGET_READOUT_P50_MS:g} ms",
        ro["plan_ms_p50"], ro["plan_ms_p50"] <= TARGET_READOUT_P50_MS, "ms",
        f"read-out + path metrics; cost equal to exact within {ro['max_rel_diff']:.1e}")
    speedups = [r["speedup"] for r in res["cref"] if "speedup" in r]
    diffs = [r["rel_diff"] for r in res["cref"] if "rel_diff" in r]
    least = min(speedups) if speedups else None
    add(f">= {TARGET_CREF_SPEEDUP:g}x faster than the C reference A* on the same query",
        least, bool(least and least >= TARGET_CREF_SPEEDUP and max(diffs) <= REL_TOL), "x",
        f"least of {len(speedups)} queries; cost equal to C's within {max(diffs, default=0):.1e}")
    for name, lm in res["landmarks"]["sets"].items():
        add(f"landmark A* ({name}) at most {TARGET_LANDMARK_RATIO:g} of exact's expansions",
            lm["ratio"], bool(lm["ratio"] is not None and lm["ratio"] <= TARGET_LANDMARK_RATIO
                              and lm["max_rel_diff"] <= REL_TOL), "x",
            f"{len(lm['rows'])} random pairs, {lm['landmarks']} landmarks, total expansions "
            f"(median per pair {fmt(lm['median_ratio'])}); same costs within "
            f"{lm['max_rel_diff']:.1e}")
    b = res["builds"]
    add(f"every field of the demo site in <= {TARGET_DEMO_BUILD_S:g} s", b["demo"]["wall_s"],
        b["demo"]["wall_s"] <= TARGET_DEMO_BUILD_S, "s", f"{b['demo']['fields']} fields")
    two = b["pit_two_profiles"]
    add(f"{pit} pit, 6 places x 2 profiles in <= {TARGET_PIT_BUILD_S:g} s on 2 cores",
        two["wall_s"], two["wall_s"] <= TARGET_PIT_BUILD_S, "s",
        f"{two['fields']} fields, {two['threads']} threads, {two['mb']:.0f} MB")
    return out


def section(res: dict[str, Any]) -> list[str]:
    """The report's markdown for :func:`run`'s results."""
    pit = f"{res['pit']}²"
    b = res["builds"]
    lines = ["## Distance fields", "",
             textwrap.dedent(f"""\
             Written by `bench/fields.py` ({res['wall_s']:.0f} s). A field is one exact
             single-source search (`planner.fields.build_field`) over the whole move graph:
             {b['pit_one_profile']['mb_per_field']:.1f} MB a field at {pit}
             ({b['pit_one_profile']['bytes_per_cell']:.2f} bytes a cell: float64 over the
             grid padded by one cell). Loaded and empty trucks of one profile share a field
             (same grade limit and rolling resistance); "two profiles" adds a 12 % grade limit.
             """), "", "### Builds", ""]
    lines.append(md_table(
        ["map", "fields", "threads", "wall s", "per field ms (median)", "MB"],
        [[name, v["fields"], v["threads"], fmt(v["wall_s"]), fmt_ms(median(v["field_ms"])),
          fmt(v["mb"], ".1f")] for name, v in b.items()]))
    ro = res["readout"]
    lines += ["", f"### Read-out at {pit}: every route between two named places", "",
              textwrap.dedent(f"""\
              `plan_ms` is `route_from_field`'s own figure (the descent kernel, the cells and
              world points as arrays, the path metrics), median of the repetitions; `answer`
              is the wall time of `planner.answer.answer` (lookup included); `encode` is
              `planned_part` (the wire JSON of the waypoints), which the dispatcher does on
              the planning thread. Exact A*'s time is its own `plan_ms`. p50 over the
              {len(ro['rows'])} routes: plan_ms {fmt_ms(ro['plan_ms_p50'])}, answer
              {fmt_ms(ro['answer_ms_p50'])}, encode {fmt_ms(ro['encode_ms_p50'])} ms."""), ""]
    lines.append(md_table(
        ["from", "to", "cells", "plan_ms", "answer ms", "encode ms", "exact A* ms",
         "exact nodes", "cost", "rel. diff to exact"],
        [[r["from"], r["to"], r["cells"], fmt_ms(r["plan_ms"]), fmt_ms(r["answer_ms"]),
          fmt_ms(r["encode_ms"]), fmt_ms(r["exact_ms"]), f"{r['exact_nodes']:,}",
          fmt(r["cost"], ".1f"), fmt(r["rel_diff"], ".1e")] for r in ro["rows"]]))
    lines += ["", "### Against the C reference A* (same run, same queries)", ""]
    lines.append(md_table(
        ["from", "to", "field plan_ms", "C ref ms", "C nodes", "speed-up", "cost",
         "rel. diff to C"],
        [[r["from"], r["to"], fmt_ms(r["field_ms"]), fmt_ms(r.get("cref_ms")),
          f"{r['cref_nodes']:,}" if "cref_nodes" in r else r.get("error", "—"),
          fmt(r.get("speedup"), ".0f"), fmt(r["cost"], ".1f"), fmt(r.get("rel_diff"), ".1e")]
         for r in res["cref"]]))
    lms = res["landmarks"]
    lines += ["", f"### Landmark A* between random cells at {pit}", "",
              textwrap.dedent(f"""\
              {lms['pairs']} seeded random pairs of reachable cells, the same pairs for
              each set of landmarks (`planner.landmarks.plan_with_landmarks`, its default
              active set): the fields of the named places, and those plus the cells the
              dispatcher picks with `[planner] landmarks` (`pick_landmarks`, farthest
              points on the plane from the places: {lms['picked']}). Against `exact` A*
              (elevation heuristic) on the same pairs."""), ""]
    lines.append(md_table(
        ["landmarks", "fields", "expansions", "exact's", "ratio", "median per pair",
         "time ms", "exact's ms", "max rel. cost diff"],
        [[name, lm["landmarks"], f"{lm['landmark_nodes']:,}", f"{lm['exact_nodes']:,}",
          fmt(lm["ratio"]), fmt(lm["median_ratio"]), fmt_ms(lm["landmark_ms"]),
          fmt_ms(lm["exact_ms"]), f"{lm['max_rel_diff']:.1e}"]
         for name, lm in lms["sets"].items()]))
    lines.append("")
    lines += ["### Targets (issue 12)", ""]
    lines.append(md_table(
        ["target", "measured", "holds", "notes"],
        [[t["target"], f"{fmt(t['measured'])} {t['unit']}", "yes" if t["holds"] else "**no**",
          t["notes"]] for t in res["targets"]]))
    return lines


def write_report(res: dict[str, Any], path: Path) -> None:
    _common.write_section_report(res, path, "Distance-field benchmark", section(res["fields"]))


def add_args(ap: argparse.ArgumentParser) -> None:
    """The options this section reads (shared with ``bench.planner``)."""
    ap.add_argument("--fields-pit", type=int, default=None,
                    help="side of the synthetic pit in cells (default 2000; 500 with --quick)")
    ap.add_argument("--landmark-pairs", type=int, default=None,
                    help="random pairs for landmark A* (default 30; 8 with --quick)")
    ap.add_argument("--landmarks", type=int, default=4,
                    help="landmarks picked beside the places' fields, as the dispatcher's "
                         "[planner] landmarks (default 4)")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1),
                    help="field build threads (default: 2, or 1 on one core)")


def settle_args(a: argparse.Namespace) -> None:
    a.fields_pit = a.fields_pit or (500 if a.quick else 2000)
    a.landmark_pairs = a.landmark_pairs or (8 if a.quick else 30)


def main(argv: Sequence[str] | None = None) -> int:
    def own_args(ap: argparse.ArgumentParser) -> None:
        ap.add_argument("--cref", type=Path, default=CREF, help="path of astar_ref.py")
        add_args(ap)

    return _common.section_main(
        argv, "fields", __doc__, run=run, write_report=write_report, add_args=own_args,
        settle_args=settle_args, seed_help="synthetic pit and pair seed")


if __name__ == "__main__":
    sys.exit(main())
