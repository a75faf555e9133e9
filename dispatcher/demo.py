"""``pitdispatch demo``: the whole system in one process, until Ctrl-C.

Part of the command-line edge (like :mod:`dispatcher.cli`): it wires the
dispatcher :class:`~dispatcher.server.Server` (with its embedded Zenoh router),
a simulated fleet (:func:`fleet_sim.run.run_shift` in real time at a
speed-up) and the dashboard, each on its own Zenoh session connected to that
router, exactly as separate processes would be. Nothing here is demo-only
logic: the same components run under ``serve``, ``sim --connect`` and
``dashboard --connect``.

Shutdown, on ``stop`` (SIGINT/SIGTERM in the CLI): the fleet stops at its
current sim time and writes its report, then the dashboard, then the service
(intake, pool, dispatcher, metrics, router session).
"""

from __future__ import annotations

import logging
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dispatcher.server import Server
from dispatcher.settings import build_settings

__all__ = ["DemoOptions", "run_demo"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoOptions:
    """What ``pitdispatch demo`` takes from its flags."""

    site: str = "demo"
    listen: str = "tcp/127.0.0.1:7447"
    metrics_port: int = 9464
    dashboard_port: int | None = 8050
    host: str = "127.0.0.1"
    workers: int = 0  # planning threads (ServiceSettings' default)
    speedup: float = 20.0
    hours: float = 8.0
    trucks: int | None = None
    seed: int = 1
    out: Path | None = None


def run_demo(opts: DemoOptions, stop: threading.Event,
             say: Callable[[str], None]) -> dict[str, Any] | None:
    """Run router + dispatcher + fleet (+ dashboard) until ``stop`` is set.

    ``say`` prints a line for the operator. The shift runs ``opts.hours`` of
    sim time at ``opts.speedup`` x real time; when it ends before ``stop``,
    the dispatcher and dashboard keep running until ``stop``. Returns the
    fleet report (None when the fleet never started).

    Raises
    ------
    ConnectionError
        A port is taken (router, metrics or dashboard).
    dispatcher.site.SiteError, ValueError
        A bad site or option.
    """
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config  # the transport, at the edge
    from fleet_sim.run import run_shift

    data = tempfile.TemporaryDirectory(prefix="pitdispatch-demo-")  # each demo starts afresh
    settings = build_settings({"site": opts.site, "listen": [opts.listen],
                               "metrics_port": opts.metrics_port, "workers": opts.workers,
                               "metrics_addr": opts.host, "dispatcher_id": "dispatcher-1",
                               "data_dir": data.name})
    with data, Server(settings) as service:
        site, keys = service.site, service.keys
        assert site is not None and keys is not None  # started
        dashboard = None
        if opts.dashboard_port is not None:
            from dispatcher.dashboard import Dashboard

            dashboard = Dashboard(ZenohBus(client_config([opts.listen])), keys, site,
                                  host=opts.host, port=opts.dashboard_port, close_bus=True)
        try:
            say(f"router      {opts.listen}  (pitdispatch sim/dashboard --connect "
                f"{opts.listen})")
            if service.metrics_server is not None:
                say(f"metrics     {service.metrics_server.url}")
            if dashboard is not None:
                say(f"dashboard   {dashboard.url}")
            n = opts.trucks or len(site.fleet)
            say(f"fleet       {n} trucks on site {site.name}, {opts.hours:g} h shift at "
                f"{opts.speedup:g}x real time; Ctrl-C to stop")
            with ZenohBus(client_config([opts.listen])) as fleet_bus:
                report = run_shift(site, fleet_bus, keys, trucks=opts.trucks, hours=opts.hours,
                                   seed=opts.seed, out_dir=opts.out, speedup=opts.speedup,
                                   progress=False, stop=stop)
            if not stop.is_set():
                say("shift over; dispatcher and dashboard stay up until Ctrl-C")
                stop.wait()
            return report
        finally:
            if dashboard is not None:
                dashboard.close()

