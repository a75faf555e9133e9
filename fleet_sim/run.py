"""One shift end to end, for the ``pitdispatch sim`` subcommand.

The CLI owns the bus (and, with ``--embedded``, the dispatcher in process on an
in-memory bus: fleet_sim never imports the service); this function owns the
simulation::

    report = run_shift(site, bus, Keys(site=site.name), trucks=12, hours=8, seed=1,
                       out_dir="out/")
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dispatcher.protocol import Keys
from dispatcher.transport import Bus
from fleet_sim.config import ShiftPlan, trucks_from_site
from fleet_sim.link import BusLink
from fleet_sim.model import Simulation
from fleet_sim.report import write_outputs

__all__ = ["run_shift"]

log = logging.getLogger(__name__)


def run_shift(site: Any, bus: Bus, keys: Keys, *, trucks: int | None, hours: float,
              seed: int | None, out_dir: str | Path | None, speedup: float | None = None,
              run_id: str | None = None, progress: bool = True, plots: bool = True,
              dispatcher_timeout_s: float = 10.0, periodic_states: bool = True,
              stop: threading.Event | None = None,
              algorithm: str | None = None, trace_period_s: float | None = None
              ) -> dict[str, Any]:
    """Run a shift of ``site`` (a ``dispatcher.site.Site``) against the dispatcher on ``bus``.

    Waits for a dispatcher's liveliness token, runs ``hours`` of sim time with
    ``trucks`` trucks of the site's fleet (all by default) and the site's
    ``[shift]`` plan, shows a tqdm bar (``progress``) and, with ``out_dir``,
    writes report.json, trips.csv and plots. ``periodic_states``: see
    :class:`~fleet_sim.link.BusLink` (off for a dispatcher in process, which is the
    only listener). Returns the report; its ``run``
    section is metadata (the run id is unique per run), the rest is a function
    of the seed and the dispatcher's answers. If ``stop`` is set during the
    run, the shift ends at the sim time reached; the report (and its
    ``duration_s``) covers that much, and ``run.stopped`` is true. Set while
    no dispatcher is alive yet, the shift is 0 s long (``run.dispatcher`` None).
    ``algorithm``: the planner algorithm the dispatcher was set to, where the
    caller knows it (``pitdispatch sim --embedded``), stored as ``run.algorithm``;
    what the routes said is under ``routes`` (``algorithms``, ``methods``, gaps).
    Where the site has ``[traffic]``, the trucks drive within the dispatcher's
    clearances (:class:`~fleet_sim.model.Simulation` ``traffic``). ``trace_period_s``:
    sample every truck's position this often into ``trace.csv``.
    Print the report with :func:`fleet_sim.report.summary_table`.

    Raises
    ------
    TimeoutError
        No dispatcher alive within ``dispatcher_timeout_s``.
    fleet_sim.model.DispatcherTimeout
        The dispatcher stopped answering during the run.
    ValueError
        A bad ``[shift]`` table or more trucks than the site has.
    """
    plan = ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))
    specs = trucks_from_site(site, trucks)
    link = BusLink(bus, keys, periodic_states=periodic_states)
    dispatcher_id = link.wait_for_dispatcher(dispatcher_timeout_s, stop)
    rid = run_id or f"sim{seed if seed is not None else 'x'}-{int(time.time())}"
    sim = Simulation(specs, plan, link, seed=seed, speedup=speedup, run_id=rid,
                     traffic=getattr(site, "traffic", None) is not None,
                     trace_period_s=trace_period_s)
    duration = hours * 3600.0
    with tqdm(total=round(duration), unit="sim s", disable=not progress) as bar:
        def tick(now: float) -> None:
            step = min(round(now), bar.total) - bar.n
            if step > 0:
                bar.update(step)

        t0 = time.monotonic()
        result = sim.run(duration, progress=tick, stop=stop)
        stopped = result.duration_s < duration
        if not stopped:
            bar.update(bar.total - bar.n)
    meta = {"site": site.name, "trucks": len(specs), "hours": hours, "seed": seed,
            "run_id": rid, "dispatcher": dispatcher_id, "mode": plan.mode,
            "speedup": speedup, "stopped": stopped, "algorithm": algorithm}
    log.info("shift of %g h with %d trucks simulated in %.1f s wall (run %s)", hours,
             len(specs), time.monotonic() - t0, rid)
    if out_dir is not None:
        return write_outputs(result, out_dir, meta=meta, plots=plots, terrain=site.terrain)
    return {"run": meta, "routes": result.route_report(), **result.report()}
