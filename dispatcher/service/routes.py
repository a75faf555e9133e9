"""Route requests: answered from the cache, refused, or planned and answered by the pool.

:meth:`RouteDesk.on_query` runs on the transport's thread (the ``plan``
queryable is ``direct``), so it blocks on nothing and touches only
thread-safe state: the current terrain (one attribute read), the cache, the
metrics, the pool. The answer to a planned request is sent from the pool's
thread. One exception goes through the control thread: a request resolved on
a terrain version that the pool replaced meanwhile is resolved again there,
once, after the swap (``retry``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from dispatcher.errors import to_error
from dispatcher.metrics import DispatcherMetrics
from dispatcher.points import cell_of_point
from dispatcher.pool import PlanOutcome
from dispatcher.protocol import Error, ErrorCode, Keys, RouteRequest, decode, encode
from dispatcher.protocol.route_body import planned_part, route_json
from dispatcher.route_cache import RouteCache
from dispatcher.service.planning import Headers, Planning
from dispatcher.service.terrain import TerrainVersions
from dispatcher.transport import Query

__all__ = ["RouteDesk"]

log = logging.getLogger(__name__)

Retry = Callable[[Query, float], None]
"""``retry(query, t0)``: resolve the request again on the control thread."""
Answers = Callable[[bytes], bool]
"""``answers(key)``: whether this dispatcher answers the request with this key (any thread)."""


class RouteDesk:
    """The route-request path of one dispatcher.

    With several dispatchers on a site each request is answered by one of them
    (``answers``: :meth:`~dispatcher.service.peers.Peers.answers_request`); the
    others end the query without a reply, so the load splits.
    """

    def __init__(self, *, planning: Planning, terrains: TerrainVersions, cache: RouteCache,
                 metrics: DispatcherMetrics, keys: Keys, headers: Headers,
                 retry: Retry, answers: Answers = lambda key: True) -> None:
        self.planning = planning
        self.terrains = terrains
        self.cache = cache
        self.metrics = metrics
        self.keys = keys
        self.headers = headers
        self.retry = retry
        self.answers = answers

    def on_query(self, query: Query, t0: float | None = None, retried: bool = False) -> None:
        """Answer a route request from the cache, refuse it, or hand it to the pool."""
        t0 = time.perf_counter() if t0 is None else t0
        try:
            req = decode(RouteRequest, query.payload)
        except Exception as exc:  # one dispatcher refuses it: the one its bytes name
            if self.answers(bytes(query.payload)):
                self.refuse(query, to_error(exc, context="route request"), t0)
            else:
                query.finalize()
            return
        if not retried and not self.answers(req.request_id.encode()):
            query.finalize()  # another dispatcher's
            return
        try:
            terrain = self.terrains.current
            start = cell_of_point(terrain, req.start, field="start")
            goal = cell_of_point(terrain, req.goal, field="goal")
            profile = self.planning.site.profile(req.profile)
            options = self.planning.options(req.algorithm, req.alpha, req.heuristic,
                                            req.max_expansions, req.mode)
            key = RouteCache.key(terrain.version, start, goal, req.profile, options)
            cached = self.cache.lookup(key)
            self.metrics.cache(cached is not None)
            if cached is not None:
                result, planned = cached
                # a carried-over entry names the version it was planned on: the reply
                # names the current one, on which the route is still legal and optimal
                self._answer(query, req.request_id, terrain.version,
                             planned if planned is not None else planned_part(result), True, t0)
                return

            def done(outcome: PlanOutcome) -> None:
                if outcome.result is not None and outcome.planned_json is not None:
                    # stored before the reply (a repeat sent on receipt hits), indexed after it
                    self.cache.put(key, outcome.result, outcome.planned_json, index=False)
                    self._answer(query, req.request_id, outcome.result.terrain_version,
                                 outcome.planned_json, False, t0)
                    self.cache.index(key)
                    r = outcome.result
                    self.metrics.plan_done(r.plan_ms, r.nodes_expanded, r.method, r.gap_pct)
                elif outcome.error is not None and outcome.error.code == ErrorCode.CONFLICT \
                        and not retried:
                    # the pool took a new terrain version while this request was resolved
                    # on the old one: resolve it again once the control thread has the swap
                    self.retry(query, t0)
                else:
                    self.refuse(query, outcome.error or Error(
                        code=ErrorCode.INTERNAL, message="the planner gave no result"), t0)

            self.planning.submit(terrain, start, goal, profile, options, done,
                                 deadline=self.planning.deadline(req.timeout_s), admit=True)
        except Exception as exc:  # every failure becomes one Error reply
            self.refuse(query, to_error(exc, context="route request"), t0)

    def _answer(self, query: Query, request_id: str, terrain_version: str, planned: bytes,
                cache_hit: bool, t0: float) -> None:
        sender, seq, stamp = self.headers.next_fields()
        query.reply(self.keys.plan(), route_json(
            sender=sender, seq=seq, stamp=stamp, route_id=f"rq-{request_id}", revision=1,
            request_id=request_id, terrain_version=terrain_version, planned=planned,
            cache_hit=cache_hit))
        self.metrics.route_ok((time.perf_counter() - t0) * 1e3)

    def refuse(self, query: Query, error: Error, t0: float) -> None:
        query.reply_err(encode(error))
        self.metrics.request("route", error.code.value)
        self.metrics.error(error.code.value)
        self.metrics.e2e((time.perf_counter() - t0) * 1e3)
