"""What a run writes: report.json (KPIs), trips.csv (one row per leg) and PNG plots."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any

from fleet_sim.model import SimResult, TripRecord

__all__ = ["write_outputs"]


def write_outputs(result: SimResult, out_dir: str | Path, *,
                  meta: Mapping[str, Any] | None = None, plots: bool = True) -> dict[str, Any]:
    """Write ``report.json``, ``trips.csv`` and (``plots``) ``tonnes.png``, ``eta.png``.

    ``meta`` (site, trucks asked for, dispatcher, ...) is stored under ``"run"``.
    Returns the report written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"run": dict(meta or {}), **result.report()}
    (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    names = [f.name for f in fields(TripRecord)]
    with (out / "trips.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        w.writerows(result.trip_rows())
    if plots:
        _plots(result, out)
    return report


def _plots(result: SimResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    t = [0.0] + [d.t_s / 3600 for d in result.dumps]
    cum = [0.0]
    for d in result.dumps:
        cum.append(cum[-1] + d.tonnes)
    ax.step(t, cum, where="post")
    ax.set_xlabel("shift time (h)")
    ax.set_ylabel("tonnes delivered")
    ax.set_title(f"{len(result.truck_ids)} trucks, {len(result.dumps)} loads")
    fig.tight_layout()
    fig.savefig(out / "tonnes.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 5))
    for loaded, colour in ((False, "tab:blue"), (True, "tab:orange")):
        xs = [tr.planned_eta_s for tr in result.trips if tr.loaded == loaded]
        ys = [tr.travel_time_s for tr in result.trips if tr.loaded == loaded]
        ax.scatter(xs, ys, s=10, c=colour, label="loaded" if loaded else "empty")
    top = max([tr.travel_time_s for tr in result.trips] + [1.0])
    ax.plot([0, top], [0, top], "k--", lw=0.8)
    ax.set_xlabel("planned eta_s")
    ax.set_ylabel("simulated travel_time_s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "eta.png", dpi=100)
    plt.close(fig)
