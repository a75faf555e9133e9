"""Assemble and run the dispatcher: settings in, a running service out.

``Server`` owns the Zenoh session, the planner pool, the metrics server and
the :class:`~dispatcher.service.Dispatcher`, and shuts them down in order:
the token and intake first, then the pool (in-flight requests are still
answered), the dispatcher's threads, the metrics server and the session. ``pitdispatch serve`` and
``pitdispatch demo`` use it.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import TracebackType

from dispatcher.metrics import DispatcherMetrics, MetricsServer
from dispatcher.pool import PlannerPool, ProcessPool, ThreadPool, warm_kernels
from dispatcher.protocol import Keys
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.settings import ServiceSettings, zenoh_config_json
from dispatcher.site import Site, load_site
from dispatcher.transport import Bus, InMemoryBus

__all__ = ["Server", "in_process"]

log = logging.getLogger(__name__)


class Server:
    """A running dispatcher built from :class:`ServiceSettings`.

    ``workers == 0`` plans in threads of this process (two of them); any
    other number starts that many worker processes on a shared-memory terrain.
    """

    def __init__(self, settings: ServiceSettings, site: Site | None = None) -> None:
        from dispatcher.transport.zenoh_bus import ZenohBus  # the transport, imported at the edge

        self.settings = settings
        self.site = site or load_site(settings.site)
        self.keys = Keys(settings.prefix, self.site.name)
        self.metrics = DispatcherMetrics(settings.dispatcher_id)
        self.metrics_server: MetricsServer | None = None
        self.pool: PlannerPool | None = None
        self.bus = ZenohBus(zenoh_config_json(settings), base_file=settings.zenoh_config)
        try:
            warm_kernels()  # load the compiled kernels once, before workers start
            limits = sorted({p.grade_limit for p in self.site.profiles.values()})
            self.pool = (ThreadPool(self.site.terrain, workers=os.cpu_count() or 1,
                                    grade_limits=tuple(limits))
                         if settings.workers == 0 else
                         ProcessPool(self.site.terrain, workers=settings.workers,
                                     grade_limits=tuple(limits)))
            self.metrics.set_workers(self.pool.workers)
            self.dispatcher = Dispatcher(
                self.site, self.bus, self.pool, keys=self.keys,
                dispatcher_id=settings.dispatcher_id, cache=RouteCache(settings.cache_entries),
                metrics=self.metrics, queue_bound=settings.queue_bound,
                max_expansions_cap=settings.max_expansions,
                plan_timeout_s=settings.plan_timeout_s,
                metrics_interval_s=settings.metrics_interval_s)
            self.dispatcher.start()
            if settings.metrics_port is not None:
                try:
                    self.metrics_server = self.metrics.serve_http(settings.metrics_port,
                                                                  settings.metrics_addr)
                except OSError as exc:  # port taken, address not local: like a zenoh listener
                    raise ConnectionError(
                        f"cannot serve /metrics on {settings.metrics_addr}:"
                        f"{settings.metrics_port}: {exc.strerror or exc}") from exc
        except BaseException:
            self.close()
            raise

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set (by a signal handler, a test or the demo)."""
        stop.wait()

    def close(self) -> None:
        """Stop in order; safe to call twice."""
        dispatcher = getattr(self, "dispatcher", None)
        if dispatcher is not None:
            dispatcher.close_intake()
        if self.pool is not None:
            self.pool.close()  # answers accepted jobs and waits for their callbacks
            self.pool = None
        if dispatcher is not None:
            dispatcher.stop()
            self.dispatcher = None  # type: ignore[assignment]
        if self.metrics_server is not None:
            self.metrics_server.close()
            self.metrics_server = None
        self.bus.close()

    def __enter__(self) -> Server:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@contextmanager
def in_process(site: Site, *, prefix: str = "mine", dispatcher_id: str = "embedded",
               threads: int = 2) -> Iterator[Bus]:
    """A dispatcher on an in-memory bus in this process; yields a client session of that bus.

    For ``pitdispatch sim --embedded`` and tests: the same service, pool
    (threads) and protocol, without a network.
    """
    bus = InMemoryBus()
    client = bus.connect()
    limits = tuple(sorted({p.grade_limit for p in site.profiles.values()}))
    pool = ThreadPool(site.terrain, workers=threads, grade_limits=limits)
    dispatcher = Dispatcher(site, bus, pool, keys=Keys(prefix, site.name),
                            dispatcher_id=dispatcher_id, cache=RouteCache(10_000),
                            metrics=DispatcherMetrics(dispatcher_id))
    dispatcher.start()
    try:
        yield client
    finally:
        dispatcher.close_intake()
        pool.close()
        dispatcher.stop()
        client.close()
        bus.close()
