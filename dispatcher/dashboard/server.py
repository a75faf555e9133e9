"""The dashboard's web server: a Starlette app over a :class:`DashboardState`, run by uvicorn.

Endpoints
---------
``/``             the page (one screen: map, tiles, charts, tables)
``/events``       server-sent events: ``state`` (the snapshot), ``history`` (new
                  history points), ``routes`` (route polylines, when they change)
``/api/state``    one JSON object: the snapshot plus ``history`` and ``routes``
``/terrain.png``  the newest terrain picture (``?v=<version>``: that version's), hillshaded,
                  covering ``terrain.extent``; it follows terrain updates (``terrain_view``)
``/static/...``   the page's script, style and vendored uPlot (no CDN)
``/healthz``      ``ok``

With a credentials file, ``/events``, ``/api/state`` and ``/terrain.png`` answer 401
(``{"code": "unauthorized", ...}``) unless the request is logged in (the API's session
cookie) or carries a bearer token of any role; the rest stays open.

:class:`Dashboard` owns the state's subscriptions on a bus, a sampler thread
and a uvicorn server on a background thread; :func:`run_dashboard` runs one
until an event is set (the CLI and ``pitdispatch demo`` use it).

Notes
-----
An open SSE stream would keep uvicorn from shutting down (it waits for open
responses). Every stream therefore also watches the dashboard's closing flag
and ends within one push period of :meth:`Dashboard.close`;
``timeout_graceful_shutdown`` is a backstop. A stream ends too when its client
disconnects, or when its login ends (both checked every push period).
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import socket
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import uvicorn
from fastapi import FastAPI
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from dispatcher.client import ConsoleClient
from dispatcher.credentials import Credentials, Identity
from dispatcher.dashboard.api import Auth, BodyLimit, create_api, error_response
from dispatcher.dashboard.state import DashboardState, TerrainInfo
from dispatcher.dashboard.terrain_view import TerrainView
from dispatcher.protocol import Error, ErrorCode, Keys
from dispatcher.transport import Bus

__all__ = ["STATIC_DIR", "Dashboard", "create_app", "run_dashboard"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
"""The page's files (package data)."""

_SSE_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
_LOCKED = Error(code=ErrorCode.UNAUTHORIZED, message=(
    "log in (POST /api/v1/session) or send 'Authorization: Bearer <token>' to see the site"))


def _json(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def _sse(event: str, data: Any) -> str:
    return f"event: {event}\ndata: {_json(data)}\n\n"


class _Control:
    """What the app shares with its owner: the closing flag and the open streams."""

    def __init__(self) -> None:
        self.closing = threading.Event()
        self.lock = threading.Lock()
        self.streams = 0
        self.served = 0


def create_app(state: DashboardState, terrain_png: Callable[[str | None], bytes | None],
               *, push_s: float = 0.5,
               heartbeat_s: float = 15.0, control: _Control | None = None,
               api: FastAPI | None = None,
               identify: Callable[[Request], Identity | None] | None = None) -> Starlette:
    """The Starlette app of the dashboard over ``state``.

    Parameters
    ----------
    state
        What the page shows; the app only reads it.
    terrain_png
        ``terrain_png(version)``: the picture of a terrain version (None: the
        newest), served at ``/terrain.png?v=<version>``; a None result gives 404
        there (the page then draws trucks on a blank map).
    push_s
        How often an SSE stream looks for changes (and for its client leaving).
    heartbeat_s
        A comment line is sent after this long without events, so proxies
        and the browser keep the stream open.
    control
        Shared closing flag and stream counter (made here when None); a
        :class:`Dashboard` passes its own.
    api
        The HTTP API (:func:`dispatcher.dashboard.api.create_api`), mounted at
        ``/api/v1`` with its schema at ``/openapi.json``; None: no API.
    identify
        Who a request is (:meth:`dispatcher.dashboard.api.Auth.identify`, the API's
        own): when given, ``/events``, ``/api/state`` and ``/terrain.png`` answer 401
        to a request it gives None (any role will do), and an open stream ends once
        its login does (a logout, an expired session). None: they are open to all.
        ``/``, ``/static`` and ``/healthz`` are always open (the login is on the page).
    """
    ctl = control or _Control()
    app_control = ctl

    def allowed(request: Request) -> bool:
        return identify is None or identify(request) is not None

    def locked(endpoint: Callable[[Request], Awaitable[Response]]
               ) -> Callable[[Request], Awaitable[Response]]:
        """``endpoint`` answering 401 (the API's error body) to whom ``identify`` refuses."""
        @functools.wraps(endpoint)  # the route keeps its name
        async def check(request: Request) -> Response:
            if not allowed(request):
                return error_response(_LOCKED, 401)
            return await endpoint(request)
        return check

    async def index(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html",
                            headers={"Cache-Control": "no-cache"})

    async def api_state(request: Request) -> Response:
        snap = state.snapshot(max_tasks=state.max_tasks)
        snap["history"] = state.history()
        snap["routes"] = state.routes()[1]
        return JSONResponse(snap, headers={"Cache-Control": "no-cache"})

    async def terrain(request: Request) -> Response:
        version = request.query_params.get("v")
        png = terrain_png(version)
        if png is None:
            what = f"terrain version {version}" if version else "a terrain for this site"
            return PlainTextResponse(f"no picture of {what}", status_code=404)
        # a version's picture never changes; the newest one does
        cache = "max-age=86400, immutable" if version else "no-cache"
        return Response(png, media_type="image/png", headers={"Cache-Control": cache})

    async def healthz(request: Request) -> Response:
        return PlainTextResponse("ok")

    async def events(request: Request) -> Response:
        async def stream() -> AsyncIterator[str]:
            with ctl.lock:
                ctl.streams += 1
                ctl.served += 1
            try:
                yield "retry: 2000\n\n"  # the browser reconnects 2 s after a drop
                version, hist_seq, routes_rev = -1, 0, -1
                last_sent = time.monotonic()
                while not ctl.closing.is_set():
                    sent = False
                    if state.version != version:
                        snap = state.snapshot()
                        version = snap["version"]
                        yield _sse("state", snap)
                        sent = True
                        points = state.history(hist_seq)
                        if points:
                            hist_seq = points[-1]["seq"]
                            yield _sse("history", points)
                        if snap["routes_rev"] != routes_rev:
                            routes_rev, routes = state.routes()
                            yield _sse("routes", routes)
                    now = time.monotonic()
                    if sent:
                        last_sent = now
                    elif now - last_sent >= heartbeat_s:
                        yield ": heartbeat\n\n"
                        last_sent = now
                    if await request.is_disconnected() or not allowed(request):
                        break  # the client left, or its login ended
                    await asyncio.sleep(push_s)
            finally:
                with ctl.lock:
                    ctl.streams -= 1

        return StreamingResponse(stream(), media_type="text/event-stream", headers=_SSE_HEADERS)

    routes = [
        Route("/", index),
        Route("/events", locked(events)),
        Route("/api/state", locked(api_state)),
        Route("/terrain.png", locked(terrain)),
        Route("/healthz", healthz),
        Mount("/static", app=StaticFiles(directory=STATIC_DIR), name="static"),
    ]
    if api is not None:
        schema = {**api.openapi(), "servers": [{"url": "/api/v1"}]}

        async def openapi(request: Request) -> Response:
            return JSONResponse(schema)

        routes += [Route("/openapi.json", openapi), Mount("/api/v1", app=BodyLimit(api))]
    app = Starlette(routes=routes)
    app.state.control = app_control
    return app


class Dashboard:
    """A running dashboard: the state on ``bus``, a sampler, and uvicorn on a thread.

    Parameters
    ----------
    bus
        The site's bus (ZenohBus or InMemoryBus). The dashboard subscribes on it
        and withdraws its subscriptions on :meth:`close`; closing the bus is
        the caller's job.
    keys
        The site's key layout.
    site
        A :class:`dispatcher.site.Site` (its terrain is drawn), or None for no map.
    host, port
        Where to listen; ``port=0`` picks a free port (read :attr:`port`).
    push_s, sample_s, history_s
        SSE push period, history sampling period, history length (seconds).

    close_bus
        Close ``bus`` in :meth:`close` too (for a session made just for the dashboard).
    credentials, api
        The HTTP API (``api``: served at ``/api/v1``, :mod:`dispatcher.dashboard.api`) and
        who may use it (None: anyone may read, nobody may act). With credentials the
        live view (``/events``, ``/api/state``, ``/terrain.png``) needs a login or a
        token too, any role; without the API that leaves tokens only.
    start_timeout_s
        How long the constructor waits for uvicorn to serve.

    Raises
    ------
    ConnectionError
        ``host:port`` cannot be bound (taken, or not a local address); nothing
        is left running.
    RuntimeError
        uvicorn did not serve within ``start_timeout_s``.

    Notes
    -----
    Like :class:`dispatcher.server.Server`, the constructor starts everything: it
    binds the socket, renders the terrain (about 0.1-0.3 s), subscribes, and
    returns once uvicorn serves on its own thread (``dashboard-http``) beside a
    sampler thread (``dashboard-sampler``); both are daemon threads.
    :meth:`close` ends every SSE stream (within ``push_s``), stops uvicorn
    (in-flight requests get at most 2 s more), joins both threads, withdraws
    the subscriptions and, with ``close_bus``, closes the bus. It is
    idempotent and safe from any thread but the two it joins. Use it as a
    context manager::

        with Dashboard(bus, keys, site, port=8050) as dash:
            print(dash.url); stop.wait()
    """

    def __init__(self, bus: Bus, keys: Keys, site: Any | None = None, *,
                 host: str = "127.0.0.1", port: int = 8050, push_s: float = 0.5,
                 sample_s: float = 1.0, history_s: float = 600.0, close_bus: bool = False,
                 start_timeout_s: float = 10.0, credentials: Credentials | None = None,
                 api: bool = True) -> None:
        if not (push_s > 0 and sample_s > 0):
            raise ValueError("push_s and sample_s must be > 0")
        terrain = getattr(site, "terrain", None)
        info = TerrainInfo.from_terrain(terrain) if terrain is not None else None
        self.state = DashboardState(keys, info, history_s=history_s, sample_s=sample_s)
        self.map = TerrainView(terrain, self.state) if terrain is not None else None
        self._control = _Control()
        auth = Auth(credentials)  # one for both: a login on the API opens the live view
        console = (create_api(ConsoleClient(bus, keys, sender="dashboard"), site, credentials,
                              auth=auth) if api else None)
        self.app = create_app(self.state, self._picture, push_s=push_s, control=self._control,
                              api=console,
                              identify=auth.identify if credentials is not None else None)
        self.sample_s = float(sample_s)
        self._bus = bus
        self._close_bus = close_bus
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            if close_bus:
                bus.close()
            raise ConnectionError(f"cannot serve the dashboard on {host}:{port}: "
                                  f"{exc.strerror or exc}") from exc
        self.host = host
        self.port = int(self._sock.getsockname()[1])
        self._server = uvicorn.Server(uvicorn.Config(
            self.app, log_level="warning", access_log=False, lifespan="off",
            timeout_graceful_shutdown=2, ws="none"))
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._start(start_timeout_s)

    @property
    def url(self) -> str:
        """The page's URL, e.g. ``http://127.0.0.1:8050/``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def open_streams(self) -> int:
        """SSE streams being served now."""
        with self._control.lock:
            return self._control.streams

    def _picture(self, version: str | None) -> bytes | None:
        return self.map.picture(version) if self.map is not None else None

    def _start(self, timeout_s: float) -> None:
        self.state.attach(self._bus)
        if self.map is not None:
            self.map.attach(self._bus, self.state.keys)
        self.state.sample()
        server = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                  name="dashboard-http", daemon=True)
        sampler = threading.Thread(target=self._sample_loop, name="dashboard-sampler",
                                   daemon=True)
        self._threads = [server, sampler]
        server.start()
        sampler.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not server.is_alive() or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"the dashboard's web server did not start on {self.url}")
            time.sleep(0.01)  # bounded wait for uvicorn's started flag (no event to wait on)
        log.info("dashboard serving %s for %s", self.url, self.state.keys.root)

    def _sample_loop(self) -> None:
        closing = self._control.closing
        next_at = time.monotonic() + self.sample_s
        while not closing.wait(max(0.0, next_at - time.monotonic())):
            self.state.sample()
            next_at += self.sample_s
            if next_at < time.monotonic():  # fell behind (suspended): skip, do not burst
                next_at = time.monotonic() + self.sample_s

    def close(self) -> None:
        """End the SSE streams, stop uvicorn and the sampler, withdraw the subscriptions."""
        if self._closed:
            return
        self._closed = True
        self._control.closing.set()
        self._server.should_exit = True
        for t in self._threads:
            t.join(timeout=10.0)
            if t.is_alive():
                log.warning("dashboard thread %s did not stop within 10 s", t.name)
        self.state.detach()
        if self.map is not None:
            self.map.close()
        self._sock.close()
        if self._close_bus:
            self._bus.close()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def run_dashboard(bus: Bus, keys: Keys, site: Any | None, host: str, port: int,
                  stop_event: threading.Event, *,
                  on_ready: Callable[[Dashboard], None] | None = None,
                  push_s: float = 0.5, credentials: Credentials | None = None,
                  api: bool = True) -> None:
    """Serve the dashboard for ``site`` on ``host:port`` until ``stop_event`` is set.

    Blocks the calling thread (any thread: no signal handlers are installed).
    ``on_ready(dashboard)``, when given, is called once the page is being served
    (``dashboard.url`` is the address, with the real port when ``port`` is 0). On return
    every SSE stream has ended, the server and sampler have stopped and the
    subscriptions on ``bus`` are withdrawn; ``bus`` itself stays open.

    Raises
    ------
    ConnectionError
        If ``host:port`` cannot be bound (nothing is left running).
    """
    with Dashboard(bus, keys, site, host=host, port=port, push_s=push_s,
                   credentials=credentials, api=api) as dash:
        if on_ready is not None:
            on_ready(dash)
        stop_event.wait()

