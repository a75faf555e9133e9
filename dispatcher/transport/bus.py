"""The transport seam: a small pub/sub + query + liveliness interface.

The service talks only to :class:`Bus`. ``dispatcher.transport.memory.InMemoryBus``
runs the service logic in tests and in-process runs without a network;
``dispatcher.transport.zenoh_bus.ZenohBus`` is the real one. Both deliver to
handlers on a thread the bus owns, never inside the transport's own callbacks,
one message at a time in arrival order; a handler must return quickly (decode,
check, enqueue) and never block on the bus. The one exception is a queryable
declared ``direct=True``: its handler runs on the thread the query arrives on
(see :meth:`Bus.queryable`).

Key expressions follow Zenoh: chunks separated by ``/``, ``*`` matches one
chunk, ``**`` matches zero or more chunks.
"""

from __future__ import annotations

import functools
import logging
import re
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

__all__ = ["TIMEOUT", "Bus", "BusClosed", "Closeable", "Query", "Reply", "key_matches"]

log = logging.getLogger(__name__)


class BusClosed(RuntimeError):
    """The bus was closed."""


class Closeable(Protocol):
    def close(self) -> None: ...


class Query(ABC):
    """A query to answer exactly once, with :meth:`reply` or :meth:`reply_err`.

    It may be answered later, from any thread (for example when a planning
    worker finishes); a second answer is ignored and logged.
    """

    key: str
    payload: bytes

    @abstractmethod
    def reply(self, key: str, payload: bytes) -> None: ...

    @abstractmethod
    def reply_err(self, payload: bytes) -> None: ...

    @abstractmethod
    def finalize(self) -> object:
        """End the query without an answer (a queryable that is not the one to answer):
        its querier stops waiting for this queryable at once."""


@dataclass(frozen=True)
class Reply:
    """One answer to :meth:`Bus.get`: ``ok`` with the replier's key, or an error payload."""

    ok: bool
    key: str | None
    payload: bytes


TIMEOUT = Reply(False, None, b"Timeout")
"""The one reply that ends a get some queryable did not answer within its timeout."""


class Bus(ABC):
    """What the dispatcher needs from a message bus."""

    @abstractmethod
    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (reliable; never raises for lack of subscribers)."""

    @abstractmethod
    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None]) -> Closeable:
        """Call ``handler(key, payload)`` for every put matching ``key_expr``."""

    @abstractmethod
    def queryable(self, key_expr: str, handler: Callable[[Query], None], *,
                  direct: bool = False) -> Closeable:
        """Call ``handler(query)`` for every query matching ``key_expr``.

        ``direct``: call it on the thread the query arrives on (the transport's
        own thread; for the in-memory bus, the querier's), not in order on the
        delivery thread. Then it runs concurrently with the other handlers and
        with itself, so it must be thread-safe, and it must do no more than a
        lookup, a reply or a hand-off: the transport cannot deliver anything
        else on that thread meanwhile.
        """

    @abstractmethod
    def get(self, key_expr: str, payload: bytes, timeout_s: float = 2.0, *,
            all_replies: bool = False) -> list[Reply]:
        """Query and collect the replies.

        None when no queryable matches; one :data:`TIMEOUT`, last, when some
        queryable did not finalize within ``timeout_s``.

        ``all_replies``: keep every ok reply, several on one key too (Zenoh's
        ``ConsolidationMode.NONE``), for a query each of several queryables
        answers with its own part (a dispatcher's task or truck list). By
        default ok replies that share a key merge into one (Zenoh's default
        consolidation), as when any one of several answers will do (a route).
        Error replies are never merged, except timeouts (above).
        """

    @abstractmethod
    def token(self, key: str) -> Closeable:
        """Declare a liveliness token; closing it (or the bus) withdraws it."""

    @abstractmethod
    def watch_alive(self, key_expr: str, handler: Callable[[str, bool], None]) -> Closeable:
        """Call ``handler(key, alive)`` for tokens appearing (True) and going (False),
        starting with the tokens alive now."""

    @abstractmethod
    def close(self) -> None:
        """Withdraw everything declared and stop delivering."""


def key_matches(key_expr: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``key_expr`` (``*`` one chunk, ``**`` any number).

    >>> key_matches("mine/demo/trucks/*/state", "mine/demo/trucks/t1/state")
    True
    >>> key_matches("mine/**", "mine/demo/a/b"), key_matches("mine/*", "mine/demo/a")
    (True, False)
    >>> key_matches("a/**/b", "a/b"), key_matches("a/**/b", "a/x/y/b")
    (True, True)
    """
    return _pattern(key_expr).fullmatch("/" + key) is not None


@functools.lru_cache(maxsize=1024)
def _pattern(key_expr: str) -> re.Pattern[str]:
    """``key_expr`` as a regular expression over ``"/" + key`` (each chunk with its slash)."""
    return re.compile("".join(
        "(?:/[^/]+)*" if chunk == "**" else "/[^/]+" if chunk == "*" else "/" + re.escape(chunk)
        for chunk in key_expr.split("/")))
