"""How the long-running subcommands (serve, dashboard, demo) learn that it is time to stop."""

from __future__ import annotations

import signal
import threading

__all__ = ["stop_on_signals"]


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set; the command waits on it, then shuts down in order.

    Installs the handlers (so call it from the main thread); a second signal
    only sets the event again.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop
