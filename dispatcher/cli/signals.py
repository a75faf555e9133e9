"""How the long-running subcommands (serve, sim, dashboard, demo) learn that it is time to stop.

A command runs inside :func:`stop_on_signals`, waits on the event it gives (or
hands it down: ``run_shift``, ``run_dashboard``, ``run_demo``), then shuts
down in order. A blocking call that cannot look at the event, opening a Zenoh
session that waits for its router, runs inside :meth:`StopEvent.raising`: a
signal there raises :class:`Stopped` out of it::

    with stop_on_signals() as stop:
        try:
            with stop.raising():
                bus = client_bus(args)
        except Stopped:
            ...  # "stopped", exit 0
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["StopEvent", "Stopped", "stop_on_signals"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived inside :meth:`StopEvent.raising`.

    A ``KeyboardInterrupt``, so the code it passes through cleans up as for
    Ctrl-C (``Server.start`` closes what it opened; a ``ZenohBus`` that was
    opening drops its session).
    """


class StopEvent(threading.Event):
    """Set by SIGINT and SIGTERM while :func:`stop_on_signals` is in force."""

    def __init__(self) -> None:
        super().__init__()
        self._raising = 0

    def on_signal(self, signum: int, frame: FrameType | None) -> None:
        """The signal handler: set the event; inside :meth:`raising`, raise :class:`Stopped`."""
        self.set()
        if self._raising:
            raise Stopped(signal.Signals(signum).name)

    @contextmanager
    def raising(self) -> Iterator[None]:
        """Within the block a signal also raises :class:`Stopped` (at once if one came already).

        Only for a blocking call of the main thread that does not look at the
        event: the exception can surface at any line inside the block.
        """
        if self.is_set():
            raise Stopped("stopped before it started")
        self._raising += 1
        try:
            yield
        finally:
            self._raising -= 1


@contextmanager
def stop_on_signals() -> Iterator[StopEvent]:
    """An event that SIGINT and SIGTERM set, for as long as the block runs.

    Installs the handlers (so enter it on the main thread) and puts the
    previous ones back on leaving; a second signal only sets the event again.
    """
    stop = StopEvent()
    previous = {sig: signal.signal(sig, stop.on_signal) for sig in _SIGNALS}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
