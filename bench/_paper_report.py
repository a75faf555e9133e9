"""``paper.md`` from the results of :mod:`bench.paper`: tables only, no prose verdicts.

The reading of these tables is ``docs/PAPER.md``, written by hand.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

from bench._common import environment_section, fmt, fmt_ms, md_table
from bench._paper_map import (
    HILL_H_M,
    HILL_SIGMA_CELLS,
    N_HILLS,
    N_OBSTACLES,
    N_SAMPLES,
    OBSTACLE_R_CELLS,
    RBF_WIDTH_CELLS,
    SAMPLE_MARGIN_CELLS,
    Z_TOP_M,
)
from bench._paper_tables import PAPER_TABLE1, PAPER_TABLE2

ALGS = ("astar", "bidirectional", "improved", "exact")


def _pct(v: Any, spec: str = ".1f") -> str:
    return fmt(v, spec)


def _share(v: Any) -> str:
    return "—" if v is None else f"{v * 100:.0f} %"


def _alpha(a: Any) -> str:
    return a if isinstance(a, str) else f"{a:g}"


def _table1(m: dict[str, Any], paper: dict[str, tuple[int, int]] | None) -> str:
    body = []
    for row in m["table1"]:
        a = _alpha(row["alpha"])
        p = paper.get(a) if paper else None
        body.append([a, fmt(p and p[0], "d"), fmt(p and p[1], "d"),
                     fmt(row["length_cells"], ".1f"), fmt(row["length_m"], ",.0f"),
                     row["steps"], fmt(row["nodes"], ","), _pct(row["gap_pct"], ".2f"),
                     fmt_ms(row["ms"])])
    heads = ["alpha", "paper length", "paper nodes", "length (cells)", "length (m)", "steps",
             "nodes", "cost gap %", "search ms"]
    if not paper:
        heads, body = heads[:1] + heads[3:], [r[:1] + r[3:] for r in body]
    return md_table(heads, body)


def _sweep(m: dict[str, Any]) -> str:
    fs, rs = m["fixed_sweep_summary"], m["random_sweep_summary"]
    body = []
    for k, f in fs["per_alpha"].items():
        r = rs["per_alpha"][k]
        a = "dynamic" if k == "dynamic" else f"{float(k):g}"
        body.append([a, fmt(f["nodes_mean"], ",.0f"), _pct(f["gap_mean_pct"], ".2f"),
                     fs["picked"].get(k, 0) if k != "dynamic" else "—",
                     fmt(r["nodes_mean"], ",.0f"), _pct(r["nodes_vs_alpha0_mean_pct"]),
                     _pct(r["gap_mean_pct"], ".2f"), _pct(r["gap_max_pct"], ".2f"),
                     _share(r["longer_than_alpha0_share"]),
                     rs["picked"].get(k, 0) if k != "dynamic" else "—"])
    return md_table(["alpha", f"{len(m['routes'])} routes: mean nodes", "mean gap %",
                     "picked by the paper's rule", f"{len(m['random_pairs'])} random pairs: "
                     "mean nodes", "node reduction vs alpha 0 (mean %)", "mean gap %",
                     "max gap %", "path longer than alpha 0", "picked by the paper's rule"],
                    body)


def _table2(m: dict[str, Any], paper: dict[str, list[tuple[int, int, float]]] | None,
            table: str = "base") -> str:
    body = []
    for alg in ALGS:
        for i, (rt, row) in enumerate(zip(m["routes"], m["fixed"][table], strict=True)):
            r = row[alg]
            p = paper.get(alg, [None] * 4)[i] if paper else None
            body.append([f"`{alg}`", rt["label"], fmt(p and p[0], "d"), fmt(p and p[1], "d"),
                         fmt(p and p[2], ".2f"), fmt(r["length_cells"], ".1f"),
                         fmt(r["length_m"], ",.0f"), r["steps"], fmt(r["nodes"], ","),
                         fmt_ms(r["ms"]), fmt_ms(r["plan_ms"]), fmt(r["cost"], ",.1f"),
                         _pct(r["gap_pct"], ".2f")])
    heads = ["algorithm", "route", "paper length", "paper nodes", "paper s", "length (cells)",
             "length (m)", "steps", "nodes", "search ms", "plan() ms", "cost", "gap %"]
    if not paper:
        heads, body = heads[:2] + heads[5:], [r[:2] + r[5:] for r in body]
    return md_table(heads, body)


def _totals(m: dict[str, Any], paper: dict[str, list[tuple[int, int, float]]] | None) -> str:
    summ = m["fixed_summary"]["base"]
    tot: dict[str, tuple[float, float]] = {
        alg: (float(sum(x[1] for x in rows)), float(sum(x[2] for x in rows)))
        for alg, rows in (paper or {}).items()}

    def red(alg: str, ref: str, k: int) -> float | None:
        if alg not in tot or ref not in tot or alg == ref or (ref == "bidirectional"
                                                              and alg == "astar"):
            return None
        return (1 - tot[alg][k] / tot[ref][k]) * 100

    body = []
    for alg in ALGS:
        s = summ[alg]
        nodes_total = sum(row[alg]["nodes"] for row in m["fixed"]["base"])
        pn, ps = tot.get(alg, (None, None))
        body.append([f"`{alg}`", fmt(pn, ",.0f"), fmt(ps, ".2f"),
                     fmt(ps / pn * 1e3 if pn and ps else None, ".1f"),
                     _pct(red(alg, "astar", 0)), _pct(red(alg, "astar", 1)),
                     _pct(red(alg, "bidirectional", 0)), _pct(red(alg, "bidirectional", 1)),
                     fmt(nodes_total, ","), fmt_ms(s["ms_sum"]),
                     fmt(nodes_total / s["ms_sum"] / 1e3 if s["ms_sum"] else None, ".2f"),
                     _pct(s.get("nodes_red_vs_astar_total")),
                     _pct(s.get("time_red_vs_astar_total")),
                     _pct(s.get("nodes_red_vs_bidirectional_total")),
                     _pct(s.get("time_red_vs_bidirectional_total")),
                     _pct(s["gap_mean_pct"], ".2f")])
    heads = ["algorithm", "paper nodes", "paper s", "paper ms per node",
             "paper: nodes vs A* %", "paper: time vs A* %", "paper: nodes vs bidir. %",
             "paper: time vs bidir. %", "nodes", "search ms", "M nodes/s", "nodes vs A* %",
             "time vs A* %", "nodes vs bidir. %", "time vs bidir. %", "mean gap %"]
    if not paper:
        heads, body = heads[:1] + heads[8:], [r[:1] + r[8:] for r in body]
    return md_table(heads, body)


def _summary(summ: dict[str, Any], *, opt8: dict[str, float] | None = None) -> str:
    body = []
    for lab, s in summ.items():
        row = [f"`{lab}`" if lab in ALGS else lab, fmt(s["nodes_mean"], ",.0f"),
               fmt(s["nodes_median"], ",.0f"),
               _pct(s.get("nodes_red_vs_astar_mean")), _pct(s.get("nodes_red_vs_astar_median")),
               _share(s.get("nodes_fewer_vs_astar_share")),
               _pct(s.get("nodes_red_vs_bidirectional_mean")),
               _share(s.get("nodes_fewer_vs_bidirectional_share")),
               fmt_ms(s["ms_median"]), fmt(s.get("time_ratio_vs_astar_geomean"), ".2f"),
               fmt(s.get("time_ratio_vs_bidirectional_geomean"), ".2f"),
               _pct(s["gap_mean_pct"], ".2f"), _pct(s["gap_max_pct"], ".2f"),
               _share(s["optimal_share"])]
        if opt8 is not None:
            row.append(_pct(opt8.get(lab), ".1f"))
        body.append(row)
    heads = ["configuration", "mean nodes", "median nodes", "nodes vs A*: mean %",
             "median %", "fewer than A*", "nodes vs bidir.: mean %", "fewer than bidir.",
             "median search ms", "time / A* (geo. mean)", "time / bidir. (geo. mean)",
             "mean gap %", "max gap %", "optimal"]
    if opt8 is not None:
        heads.append("mean cost vs 8-move optimum %")
    return md_table(heads, body)


def _opt8(rows: list[dict[str, dict[str, Any]]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for lab in rows[0]:
        vals = [r[lab].get("vs_opt8_pct") for r in rows]
        nums = [float(v) for v in vals if v is not None]
        if len(nums) == len(vals):
            out[lab] = sum(nums) / len(nums)
    return out


def _claims(res: dict[str, Any]) -> str:
    body = [[c["map"], c["where"], c["claim"], c["paper"], c["measured"], c["better_share"],
             c["claim_share"], c["verdict"]] for c in res["claims"]]
    return md_table(["map", "routes", "claim", "paper", "measured", "improved better / "
                     "no longer / optimal on", "claim reached on", "mechanical verdict"], body)


def _cells(res: dict[str, Any]) -> str:
    body = [[fmt(r["cell_m"], "g"), fmt(r["map_m"], ",.0f"),
             _pct(r["median_orth_grade_pct"]), _pct(r["steep_orth_moves_pct"]),
             _pct(r["largest_component_pct_8"]), "yes" if r["endpoints_connected_8"] else
             f"no ({r['endpoint_components_8']} parts)",
             _pct(r["largest_component_pct_4"]), "yes" if r["endpoints_connected_4"] else
             f"no ({r['endpoint_components_4']} parts)"] for r in res["cell_sweep"]]
    return md_table(["cell (m)", "map side (m)", "median grade of a 4-move %",
                     "4-moves over 15 % (%)", "largest 8-move component (% of cells)",
                     "8 endpoints connected, 8 moves", "largest 4-move component (%)",
                     "8 endpoints connected, 4 moves"], body)


def _seeds(res: dict[str, Any]) -> str:
    body = []
    for r in res["map_seeds"]:
        s = r["summary"]
        if not s:
            body.append([r["seed"], 0, r["unreachable_routes"]] + ["—"] * 6)
            continue
        imp, bid = s["improved"], s["bidirectional"]
        body.append([r["seed"], r["routes"], r["unreachable_routes"],
                     _pct(imp.get("nodes_red_vs_astar_total")),
                     _pct(imp.get("nodes_red_vs_bidirectional_total")),
                     _pct(bid.get("nodes_red_vs_astar_total")),
                     _pct(imp["gap_mean_pct"], ".2f"), _pct(imp["gap_max_pct"], ".2f"),
                     _pct(bid["gap_max_pct"], ".2f")])
    return md_table(["map seed", "routes", "unreachable (8 moves)", "improved: nodes vs A* %",
                     "improved: nodes vs bidir. %", "bidir.: nodes vs A* %",
                     "improved: mean gap %", "improved: max gap %", "bidir.: max gap %"], body)


def write_report(res: dict[str, Any], path: Path) -> None:
    env, st = res["env"], res["settings"]
    L: list[str] = ["# The paper's experiments, reproduced", ""]
    L.append(f"Written by `bench/paper.py` ({'quick smoke run' if st['quick'] else 'full run'}):"
             f" `{st['command']}`, {env['date_utc']} UTC, {st['wall_s']:.0f} s in all. The "
             f"reading of these tables is `docs/PAPER.md`. Times are medians of repeated "
             f"runs on a shared {env['nproc']}-core machine (load average "
             f"{env['loadavg_at_start']} at the start, {st['loadavg_at_end']} at the end): "
             f"differences under about 20 % are noise. Nodes expanded are deterministic.")
    L.append("")
    L += environment_section(env)
    L.append("## Method")
    L.append("")
    L.append(textwrap.dedent(f"""\
        - One cost model for every algorithm (METHOD.md): 8 moves (4 in the 4-move tables),
          no corner cutting, a move steeper than {st['grade_limit_pct']:g} % is impassable,
          step cost eq. 6 `sqrt(L² + dz²) · (1 + |dz| / L / f)` with f = {st['f']:g}
          (`VehicleProfile()`, loaded truck). The algorithms differ only in how they search.
        - **Nodes** = `PlanResult.nodes_expanded`: nodes taken from an open list and expanded,
          both sides summed for the two-sided searches (the paper's "nodes searched").
        - **Search ms**: the search alone (`planner.search._run` on the prebuilt move graph),
          median of the repetitions; **plan() ms** adds the start/goal checks and the path
          metrics (Table II only). The paper's times are MATLAB seconds: compare ratios.
        - **Gap** = cost / optimum - 1, the optimum being `exact`'s cost on the same move
          graph (same connectivity). Lengths: `length (m)` is the 3-D route length;
          `length (cells)` the horizontal length over the cell size (a straight move 1, a
          diagonal √2), comparable with the paper's 94-98; `steps` the number of moves.
        - Reductions: `1 - x / ref`; over the fixed routes of the sums (as the paper's
          66.28 % etc. are), over random pairs the mean and median of the per-route values;
          time ratios over random pairs are geometric means of the per-route ratios.
        - Random pairs: start and goal uniform among free cells, `default_rng({st['pairs_seed']})`,
          at least a quarter of the map side apart, connected with 8 and with 4 moves
          (rejections counted below).
        - Paper map (`bench/_paper_map.py`): {N_HILLS} Gaussian hills (heights
          U{HILL_H_M} m, widths U{HILL_SIGMA_CELLS} cells) scaled to {Z_TOP_M:g} m at the top,
          conditioned through the paper's 8 endpoints by a Gaussian RBF about
          {RBF_WIDTH_CELLS:g} cells wide; {N_SAMPLES} points sampled uniformly with a
          {SAMPLE_MARGIN_CELLS:g}-cell margin plus the 8 endpoints, gridded by
          `scipy.interpolate.griddata` (linear); {N_OBSTACLES} obstacle discs of radius
          U{OBSTACLE_R_CELLS} cells away from the endpoints; seed {st['seed']},
          cells of {st['cell_m']:g} m."""))
    L.append("")
    if res.get("claims"):
        L.append("## Headline claims")
        L.append("")
        L.append("`measured`: the change `improved` makes (fixed routes: of the totals, as "
                 "the paper computes its percentages; random pairs: mean of the per-route "
                 "changes for nodes, geometric mean of the per-route time ratios for time). "
                 "The next column is the share of routes where `improved` expanded fewer "
                 "nodes / ran faster / was no longer / was optimal; `claim reached on` the "
                 "share where the reduction reached the paper's figure. Mechanical verdict "
                 "for reductions: holds (within 5 points or better), weaker (same direction, "
                 "smaller), within noise (time, under 20 %), does not hold (the other way).")
        L.append("")
        L.append(_claims(res))
        L.append("")
    if res.get("cell_sweep"):
        L.append(f"## Paper map: which cell size is drivable (seed {st['seed']}, no obstacles)")
        L.append("")
        L.append("The gridded z does not depend on the cell size, only the grades do.")
        L.append("")
        L.append(_cells(res))
        L.append("")
    for m in res["maps"]:
        paper = m["map"] == "paper50"
        d = m["describe"]
        title = (f"Paper map 50² at {m['cell_m']:g} m" if paper else
                 f"Synthetic pit {m['rows']}² at {m['cell_m']:g} m")
        L.append(f"## {title}")
        L.append("")
        if paper:
            L.append(f"z {d['z_min_m']:.1f} to {d['z_max_m']:.1f} m, {d['blocked_cells']} "
                     f"blocked cells in {len(d['obstacles'])} discs ({d['obstacle_draws']} "
                     f"draws), endpoint z as gridded: "
                     f"{', '.join(f'{z:.1f}' for z in d['endpoint_z_m'])} m. Pair 2 starts "
                     f"at (31, 1) as in the paper's Table II (its text says (32, 1)).")
        else:
            L.append(f"`build_open_pit({m['rows']}, {m['cell_m']:g}, seed={d['seed']})`: z "
                     f"{d['z_min_m']:.0f} to {d['z_max_m']:.0f} m, {d['n_benches']} benches "
                     f"of {d['bench_height_m']:.1f} m, ramp at {d['ramp_grade'] * 100:.1f} %, "
                     f"{d['blocked_cells']:,} blocked cells. Routes between named "
                     f"locations (cells: " + ", ".join(f"{k} {tuple(v)}" for k, v in
                                                       d["locations"].items()) + ").")
        rs = m["random_stats"]
        L.append("")
        L.append(f"Timed repetitions: {m['reps']} on the fixed routes, {m['random_reps']} per "
                 f"random pair. Random pairs: {rs['accepted']} accepted of {rs['draws']} draws "
                 f"({rs['too_close']} too close, {rs['unreachable_8']} unreachable with 8 "
                 f"moves, {rs['unreachable_4_only']} reachable with 8 but not 4 moves).")
        L.append("")
        t1 = m["routes"][m["table1_route"]]
        L.append(f"### Table I: alpha sweep of `improved`, {t1['label']} "
                 f"{tuple(t1['start'])} → {tuple(t1['goal'])}")
        L.append("")
        if paper:
            L.append("The paper's Table I route is not named (\"randomly positioned\"); pair 1 "
                     "is used here (its Manhattan distance, 94 cells, is the paper's Table I "
                     "length).")
            L.append("")
        L.append(_table1(m, PAPER_TABLE1 if paper else None))
        L.append("")
        L.append("The same sweep over all fixed routes and the random pairs (the paper's "
                 "rule picks, per route, the fixed alpha with the fewest nodes among those "
                 "whose path is no longer than alpha 0's):")
        L.append("")
        L.append(_sweep(m))
        L.append("")
        L.append("### Table II: four routes, four algorithms")
        L.append("")
        L.append(_table2(m, PAPER_TABLE2 if paper else None))
        L.append("")
        L.append("Totals over the four routes (the paper's headline percentages are "
                 "reductions of these totals):")
        L.append("")
        L.append(_totals(m, PAPER_TABLE2 if paper else None))
        L.append("")
        n = len(m["random_pairs"])
        L.append(f"### {n} random pairs")
        L.append("")
        L.append(_summary(m["random_summary"]["base"]))
        L.append("")
        L.append("### 4 moves instead of 8")
        L.append("")
        L.append("Every row with `connectivity=4`; reductions are against this table's own "
                 "`astar` and `bidirectional` rows, gaps against the 4-move optimum; the last "
                 "column is the cost against the 8-move optimum of the same route. Fixed "
                 "routes:")
        L.append("")
        L.append(_summary(m["fixed_summary"]["conn4"], opt8=_opt8(m["fixed"]["conn4"])))
        L.append("")
        L.append("Table II with 4 moves, route by route:")
        L.append("")
        L.append(_table2(m, PAPER_TABLE2 if paper else None, "conn4"))
        L.append("")
        L.append(f"{n} random pairs:")
        L.append("")
        L.append(_summary(m["random_summary"]["conn4"], opt8=_opt8(m["random"]["conn4"])))
        L.append("")
        L.append("### The elevation-aware heuristic in every algorithm")
        L.append("")
        L.append("`heuristic=\"elevation\"`: `max(d_xy, |dz| / i_max) + |dz| / f` instead of "
                 "eq. 7 (`exact` is unchanged, and `astar` with it is the same search). "
                 "Reductions are against this table's own `astar` and `bidirectional` rows; "
                 "compare with the 8-move tables above for the change the heuristic makes. "
                 "Fixed routes:")
        L.append("")
        L.append(_summary(m["fixed_summary"]["elevation"]))
        L.append("")
        L.append(f"{n} random pairs:")
        L.append("")
        L.append(_summary(m["random_summary"]["elevation"]))
        L.append("")
        L.append("### Variants: balance, heuristic and alpha")
        L.append("")
        if not st.get("has_balance"):
            L.append("`PlanOptions.balance` does not exist in this planner: only the "
                     "heuristic and alpha variants are measured.")
            L.append("")
        L.append("8 moves. Reductions against the paper's `astar` and `bidirectional` (eq. 7 "
                 "with alpha 0, alternate sides); `astar, alpha = 1` is A* with the "
                 "Manhattan term alone, for contrast with the 4-move table. Fixed routes:")
        L.append("")
        L.append(_summary(m["fixed_summary"]["variants"]))
        L.append("")
        L.append(f"{n} random pairs:")
        L.append("")
        L.append(_summary(m["random_summary"]["variants"]))
        L.append("")
    if res.get("map_seeds"):
        L.append(f"## The paper map rebuilt with other seeds ({st['cell_m']:g} m cells)")
        L.append("")
        L.append("Table II's four pairs, 8 moves, nodes and gaps only (pairs not connected "
                 "with 8 moves on that map are left out).")
        L.append("")
        L.append(_seeds(res))
        L.append("")
    if res.get("figures"):
        L.append("## Figures")
        L.append("")
        L.extend(f"- `{f}`" for f in res["figures"])
        L.append("")
    path.write_text("\n".join(L))
