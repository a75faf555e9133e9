"""The transport: the :class:`Bus` seam and its in-memory implementation.

``dispatcher.transport.zenoh_bus`` holds the Zenoh one; it is the only module of
the service that imports zenoh, and it is imported only where a session is opened
(the CLI, the server), never by this package's ``__init__``.
"""

from dispatcher.transport.bus import TIMEOUT, Bus, BusClosed, Closeable, Query, Reply, key_matches
from dispatcher.transport.memory import InMemoryBus

__all__ = ["TIMEOUT", "Bus", "BusClosed", "Closeable", "InMemoryBus", "Query", "Reply",
           "key_matches"]
