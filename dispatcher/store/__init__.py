"""The durable store: what the dispatcher writes before it acknowledges, resumed on restart.

::

    TaskStore               the seam (dispatcher.store.base)
    ├── SqliteStore         one SQLite file, <data_dir>/pitdispatch.sqlite3 (open_store)
    └── PostgresStore       a PostgreSQL database several dispatchers share (postgresql://)

    StoreError              cannot open or use the store; the message names the file, or
                            the server by its URL without the password
    Fenced                  a fenced write refused (dispatcher.store.leasing: leases, claims)

``PostgresStore`` is imported on first use (``open_url``, or the name itself),
so psycopg loads only for a PostgreSQL store.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

from dispatcher.store.base import (
    LEGS,
    Cell,
    Fence,
    Fenced,
    Lease,
    StoredLeg,
    StoredTask,
    StoredTerrainUpdate,
    StoreError,
    TaskStore,
    terrain_digest,
)
from dispatcher.store.sqlite import STORE_FILE, SqliteStore, open_store

if TYPE_CHECKING:
    from dispatcher.store.postgres import PostgresStore

__all__ = ["LEGS", "STORE_FILE", "Cell", "Fence", "Fenced", "Lease", "PostgresStore",
           "SqliteStore", "StoreError", "StoredLeg", "StoredTask", "StoredTerrainUpdate",
           "TaskStore", "open_store", "open_url", "terrain_digest"]


def __getattr__(name: str) -> Any:
    if name == "PostgresStore":
        from dispatcher.store.postgres import PostgresStore

        return PostgresStore
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def open_url(url: str | None, data_dir: str | os.PathLike[str]) -> TaskStore:
    """The store a dispatcher is configured with: ``url`` if given, else SQLite in ``data_dir``.

    ``sqlite:///PATH`` opens that file (``sqlite:////abs/path`` or ``sqlite:///rel/path``);
    ``postgresql://[user[:password]@]host[:port]/dbname[?param=value...]`` (or
    ``postgres://``) connects to that database (:class:`PostgresStore`).

    Raises
    ------
    StoreError
        A URL of another kind, a file the store refuses, or a server that cannot be
        reached or whose database is not a store of this schema. The URL's password
        is in no message.
    """
    if url is None:
        return open_store(data_dir)
    scheme, sep, rest = url.partition("://")
    if scheme == "sqlite" and sep and rest.startswith("/") and len(rest) > 1:
        return SqliteStore(rest[1:])
    if scheme in ("postgresql", "postgres") and sep:
        from dispatcher.store.postgres import PostgresStore

        return PostgresStore(url)
    from dispatcher.store.postgres import display_url  # the URL may carry a password

    raise StoreError(f"store URL {display_url(url)!r}: expected sqlite:///PATH or "
                     "postgresql://[user@]host[:port]/dbname")
