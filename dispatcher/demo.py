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

``secure``: the router listens on TLS only with client certificates (mTLS) and
the access control of :mod:`dispatcher.acl` (deny by default), certificates
made on the fly in a temporary directory by ``deploy/zenoh/make-certs.sh``
(openssl): the dispatcher, the fleet (``fleet-sim``) and the dashboard each
connect with their own. The dashboard runs behind a login: a user
``operator`` with a random password, printed once. ``/metrics`` stays on
loopback (as always by default).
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
    secure: bool = False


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
    listen = opts.listen
    secure = _Secure.make(Path(data.name), opts) if opts.secure else None
    if secure is not None:
        listen = secure.listen
    settings = build_settings({"site": opts.site, "listen": [listen],
                               "metrics_port": opts.metrics_port, "workers": opts.workers,
                               "metrics_addr": opts.host, "dispatcher_id": "dispatcher-1",
                               "data_dir": data.name,
                               **({"zenoh_config": secure.router} if secure else {})})

    def client(name: str) -> ZenohBus:
        return ZenohBus(client_config([listen]),
                        base_file=secure.client(name) if secure else None)

    with data, Server(settings) as service:
        site, keys = service.site, service.keys
        assert site is not None and keys is not None  # started
        dashboard = None
        if opts.dashboard_port is not None:
            from dispatcher.dashboard import Dashboard

            # a console: its API acts for logged-in operators, so its session is an operator's
            dashboard = Dashboard(client("operator" if secure else "dashboard"), keys, site,
                                  host=opts.host, port=opts.dashboard_port, close_bus=True,
                                  credentials=secure.credentials if secure else None)
        try:
            say(f"router      {listen}  (pitdispatch sim/dashboard --connect {listen}"
                + (f" --zenoh-config {secure.client('dashboard')})" if secure else ")"))
            if secure is not None:
                say(f"security    mTLS with access control (deny by default); certificates "
                    f"in {secure.certs}")
            if service.metrics_server is not None:
                say(f"metrics     {service.metrics_server.url}")
            if dashboard is not None:
                say(f"dashboard   {dashboard.url}" + (
                    f"  (log in as operator, password {secure.password})" if secure else ""))
            n = opts.trucks or len(site.fleet)
            say(f"fleet       {n} trucks on site {site.name}, {opts.hours:g} h shift at "
                f"{opts.speedup:g}x real time; Ctrl-C to stop")
            with client("fleet-sim") as fleet_bus:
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



@dataclass(frozen=True)
class _Secure:
    """The secure demo's PKI, router config, client configs and dashboard login."""

    listen: str
    certs: Path
    router: Path
    password: str
    credentials: Any

    @staticmethod
    def make(tmp: Path, opts: DemoOptions) -> _Secure:
        """Certificates for this host's router and the demo's identities, and their files.

        Raises ValueError when the listen endpoint is not ``tcp/`` or ``tls/`` or the
        certificates cannot be made (no openssl, no ``deploy/zenoh/make-certs.sh``).
        """
        import json
        import secrets
        import shutil
        import subprocess

        from dispatcher.acl import identities, router_file
        from dispatcher.credentials import load_credentials, password_entry
        from dispatcher.protocol import Keys
        from dispatcher.site import load_site

        proto, _, where = opts.listen.partition("/")
        if proto not in ("tcp", "tls") or ":" not in where:
            raise ValueError(f"--secure needs a tcp/HOST:PORT or tls/HOST:PORT endpoint, "
                             f"got {opts.listen!r}")
        host = where.rsplit(":", 1)[0]
        script = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "make-certs.sh"
        if shutil.which("openssl") is None or not script.is_file():
            raise ValueError("--secure makes certificates with openssl and the repository's "
                             "deploy/zenoh/make-certs.sh: one of them is missing")
        site = load_site(opts.site)
        who = identities([t.truck_id for t in site.fleet], operators=["operator"],
                         dashboards=["dashboard"], fleet_sims=["fleet-sim"])
        certs = tmp / "certs"
        names = ",".join(dict.fromkeys(["localhost", host, "127.0.0.1"]))
        done = subprocess.run(["bash", str(script), str(certs), names, "dispatcher-1",
                               "operator", "dashboard", "fleet-sim"],
                              capture_output=True, text=True, timeout=120, check=False)
        if done.returncode != 0:
            raise ValueError(f"making the demo's certificates failed: {done.stderr[-500:]}")
        router = tmp / "router.json5"
        router.write_text(json.dumps(router_file(Keys("mine", site.name), who, "mtls",
                                                 certs=str(certs))))
        password = secrets.token_urlsafe(9)
        creds = tmp / "credentials.toml"
        creds.write_text(password_entry("operator", "operator", password))
        return _Secure(listen=f"tls/{where}", certs=certs, router=router, password=password,
                       credentials=load_credentials(creds))

    def client(self, name: str) -> Path:
        """The client config file of identity ``name`` (written once)."""
        import json

        from dispatcher.acl import mtls_client

        path = self.certs.parent / f"client-{name}.json5"
        if not path.exists():
            path.write_text(json.dumps(mtls_client(str(self.certs), name)))
        return path
