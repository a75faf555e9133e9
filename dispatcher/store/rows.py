"""What both stores read and write the same way: cells as bytes, rows as stored records.

Each store runs its own SQL (its own parameter style and types); the rows its
queries return have the same columns in the same order, and these functions
turn them into the records of :mod:`dispatcher.store.base`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from dispatcher.protocol import HaulTask, TaskStatus, TerrainUpdate, decode
from dispatcher.store.base import Cell, StoredLeg, StoredTask, StoredTerrainUpdate

__all__ = ["blob_cells", "cells_blob", "tasks_of_rows", "terrain_updates_of_rows"]

_CELL = np.dtype("<i4")


def cells_blob(cells: Sequence[Cell]) -> bytes:
    """``cells`` as little-endian int32 ``(col, row)`` pairs (OverflowError beyond int32)."""
    arr = np.asarray(cells, dtype=_CELL)
    if arr.size and (arr.ndim != 2 or arr.shape[1] != 2):
        raise ValueError(f"cells are (col, row) pairs, not an array of shape {arr.shape}")
    return arr.tobytes()


def blob_cells(blob: bytes) -> tuple[Cell, ...]:
    """The inverse of :func:`cells_blob`."""
    pairs: list[list[int]] = np.frombuffer(blob, dtype=_CELL).reshape(-1, 2).tolist()
    return tuple((c, r) for c, r in pairs)


def tasks_of_rows(tasks: Iterable[Sequence[Any]],
                  legs: Iterable[Sequence[Any]]) -> list[StoredTask]:
    """Stored tasks from rows ``(task_id, message, content, status, hauled, owner, epoch)``
    and their
    legs' rows ``(task_id, route_id, leg, revision, version, goal_col, goal_row,
    start_col, start_row, profile, eta_s, cells, message, done)``, in the tasks' order."""
    by_task: dict[str, list[StoredLeg]] = {}
    for (task_id, route_id, leg, revision, version, goal_col, goal_row, start_col, start_row,
         profile, eta_s, cells, message, done) in legs:
        by_task.setdefault(task_id, []).append(StoredLeg(
            route_id, leg, revision, version, (goal_col, goal_row), (start_col, start_row),
            profile, eta_s, blob_cells(cells), bytes(message), bool(done)))
    return [StoredTask(decode(HaulTask, message), content,
                       None if status is None else decode(TaskStatus, status),
                       bool(hauled), tuple(by_task.get(task_id, ())), owner, int(epoch))
            for task_id, message, content, status, hauled, owner, epoch in tasks]


def terrain_updates_of_rows(rows: Iterable[Sequence[Any]]) -> list[StoredTerrainUpdate]:
    """Stored terrain updates from rows ``(seq, message, version_before, version_after)``."""
    return [StoredTerrainUpdate(seq, decode(TerrainUpdate, message), before, after)
            for seq, message, before, after in rows]
