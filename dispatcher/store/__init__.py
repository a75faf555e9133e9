"""The durable store: what the dispatcher writes before it acknowledges, resumed on restart.

::

    TaskStore               the seam (dispatcher.store.base)
    └── SqliteStore         one SQLite file, <data_dir>/pitdispatch.sqlite3 (open_store)

    StoreError              cannot open or use the store; the message names the file
"""

import os

from dispatcher.store.base import (
    LEGS,
    Cell,
    StoredLeg,
    StoredTask,
    StoredTerrainUpdate,
    StoreError,
    TaskStore,
)
from dispatcher.store.sqlite import STORE_FILE, SqliteStore, open_store

__all__ = ["LEGS", "STORE_FILE", "Cell", "SqliteStore", "StoreError", "StoredLeg", "StoredTask",
           "StoredTerrainUpdate", "TaskStore", "open_store", "open_url"]


def open_url(url: str | None, data_dir: str | os.PathLike[str]) -> TaskStore:
    """The store a dispatcher is configured with: ``url`` if given, else SQLite in ``data_dir``.

    ``sqlite:///PATH`` opens that file (``sqlite:////abs/path`` or ``sqlite:///rel/path``).

    Raises
    ------
    StoreError
        A URL of another kind (``postgresql://`` is not built yet), or a file the
        store refuses.
    """
    if url is None:
        return open_store(data_dir)
    scheme, sep, rest = url.partition("://")
    if scheme == "sqlite" and sep and rest.startswith("/") and len(rest) > 1:
        return SqliteStore(rest[1:])
    if scheme in ("postgresql", "postgres"):
        raise StoreError("a PostgreSQL store is not built yet; use sqlite:///PATH or "
                         "--data-dir")
    raise StoreError(f"store URL {url!r}: expected sqlite:///PATH")
