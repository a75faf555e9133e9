"""Assemble and run the dispatcher: settings in, a running service out.

:class:`Server` owns the Zenoh session, the planner pool, the metrics server
and the :class:`~dispatcher.service.Dispatcher`. :meth:`Server.start` opens
them; :meth:`Server.close` shuts them down in order: the token and intake
first, then the pool (in-flight requests are still answered), the
dispatcher's threads, the metrics server and the session. ``pitdispatch
serve`` and ``pitdispatch demo`` use it; :func:`in_process` runs the same
dispatcher on an in-memory bus (``pitdispatch sim --embedded``, tests).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from types import TracebackType

from dispatcher.metrics import DispatcherMetrics, MetricsServer
from dispatcher.pool import PlannerPool, ProcessPool, ThreadPool, warm_kernels
from dispatcher.pool.fields import FieldPolicy, field_policy
from dispatcher.protocol import Keys
from dispatcher.route_cache import RouteCache
from dispatcher.service import Dispatcher
from dispatcher.settings import ServiceSettings, zenoh_config_json
from dispatcher.site import Site, load_site
from dispatcher.store import TaskStore, open_url
from dispatcher.transport import Bus, InMemoryBus

__all__ = ["Server", "in_process"]

log = logging.getLogger(__name__)


def _grade_limits(site: Site) -> tuple[float, ...]:
    """The grade limits of the site's profiles: the move graphs every pool prepares."""
    return tuple(sorted({p.grade_limit for p in site.profiles.values()}))


def site_fields(site: Site) -> FieldPolicy:
    """The distance fields a site's dispatcher keeps: its profiles, its memory cap.

    Built by one background thread per two cores (at least one), so planning keeps the rest.
    """
    return field_policy(list(site.profiles.values()), site.planner.field_memory_mb,
                        threads=(os.cpu_count() or 1) // 2, landmarks=site.planner.landmarks)


class Server:
    """A dispatcher built from :class:`ServiceSettings`; :meth:`start` runs it.

    ``workers == 0`` (the default) plans in one thread per core of this process
    (the kernels release the GIL); ``workers = N`` starts N worker processes
    on a shared-memory terrain, for crash isolation. ``with Server(settings) as
    server:`` starts it and closes it on leaving the block.
    """

    def __init__(self, settings: ServiceSettings, site: Site | None = None) -> None:
        self.settings = settings
        self.site = site
        self.keys: Keys | None = None
        self.metrics = DispatcherMetrics(settings.dispatcher_id)
        self.bus: Bus | None = None
        self.pool: PlannerPool | None = None
        self.dispatcher: Dispatcher | None = None
        self.store: TaskStore | None = None
        self.metrics_server: MetricsServer | None = None

    def start(self) -> Server:
        """Load the site, open the session, start the pool, the dispatcher and ``/metrics``.

        Raises
        ------
        dispatcher.site.SiteError
            A bad site.
        dispatcher.store.StoreError
            The task store cannot be opened, or belongs to another site's terrain.
        ConnectionError
            A Zenoh endpoint or the metrics port cannot be used.
        ValueError
            A Zenoh config file zenoh or pitdispatch refuses.
        """
        from dispatcher.transport.zenoh_bus import ZenohBus  # the transport, at the edge

        s = self.settings
        try:
            site = self.site = self.site or load_site(s.site)
            self.keys = Keys(s.prefix, site.name)
            metrics = self.metrics
            self.bus = ZenohBus(zenoh_config_json(s), base_file=s.zenoh_config)
            self.store = open_url(s.store, s.data_dir)
            warm_kernels()  # load the compiled kernels once, before any request or worker
            self.pool = (ThreadPool(site.terrain, workers=os.cpu_count() or 1,
                                    grade_limits=_grade_limits(site),
                                    fields=site_fields(site))
                         if s.workers == 0 else
                         ProcessPool(site.terrain, workers=s.workers,
                                     grade_limits=_grade_limits(site),
                                     fields=site_fields(site)))
            metrics.set_workers(self.pool.workers)
            self.dispatcher = Dispatcher(
                site, self.bus, self.pool, keys=self.keys, dispatcher_id=s.dispatcher_id,
                cache=RouteCache(s.cache_entries, max_bytes=int(s.cache_mb * 1e6)),
                metrics=metrics, queue_bound=s.queue_bound,
                finished_tasks_kept=s.finished_tasks_kept,
                max_expansions_cap=s.max_expansions, plan_timeout_s=s.plan_timeout_s,
                request_timeout_s=s.request_timeout_s, truck_silence_s=s.truck_silence_s,
                progress_deadline_s=s.progress_deadline_s,
                lease_ttl_s=s.lease_ttl_s,
                metrics_interval_s=s.metrics_interval_s, store=self.store)
            self.dispatcher.start()
            if s.metrics_port is not None:
                try:
                    self.metrics_server = metrics.serve_http(s.metrics_port, s.metrics_addr)
                except OSError as exc:  # port taken, address not local: like a zenoh listener
                    raise ConnectionError(
                        f"cannot serve /metrics on {s.metrics_addr}:{s.metrics_port}: "
                        f"{exc.strerror or exc}") from exc
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop in order; safe to call twice, and after a failed :meth:`start`."""
        if self.dispatcher is not None:
            self.dispatcher.close_intake()
        if self.pool is not None:
            self.pool.close()  # answers accepted jobs and waits for their callbacks
            self.pool = None
        if self.dispatcher is not None:
            self.dispatcher.stop()
            self.dispatcher = None
        if self.metrics_server is not None:
            self.metrics_server.close()
            self.metrics_server = None
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.store is not None:
            self.store.close()
            self.store = None

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@contextmanager
def in_process(site: Site, *, prefix: str = "mine", dispatcher_id: str = "embedded",
               threads: int = 2, cache_entries: int = 10_000, cache_mb: float = 256.0,
               finished_tasks_kept: int = 1000,
               store: TaskStore | None = None) -> Iterator[Bus]:
    """A dispatcher on an in-memory bus in this process; yields a client session of that bus.

    For ``pitdispatch sim --embedded``, benchmarks and tests: the same service,
    pool (threads) and protocol, without a network. ``store`` (owned by the
    caller) and the limits: as for :class:`~dispatcher.service.Dispatcher` and
    :class:`~dispatcher.route_cache.RouteCache`; no store by default.
    """
    bus = InMemoryBus()
    client = bus.connect()
    # the pool plans on a terrain object of its own (the same version): its distance fields
    # live with that object, not on a built-in site's shared one that other code plans on
    pool = ThreadPool(site.terrain.replace(), workers=threads,
                      grade_limits=_grade_limits(site), fields=site_fields(site))
    dispatcher = Dispatcher(site, bus, pool, keys=Keys(prefix, site.name),
                            dispatcher_id=dispatcher_id,
                            cache=RouteCache(cache_entries, max_bytes=int(cache_mb * 1e6)),
                            metrics=DispatcherMetrics(dispatcher_id), store=store,
                            finished_tasks_kept=finished_tasks_kept)
    dispatcher.start()
    try:
        yield client
    finally:
        dispatcher.close_intake()
        pool.close()
        dispatcher.stop()
        client.close()
        bus.close()
