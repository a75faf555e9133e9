"""The distance fields of the current terrain, built in the background for a planner pool.

A :class:`FieldKeeper` follows the pool's terrain: on each new version it
starts a background thread that builds the field of every named location of
that terrain for every distinct (grade limit, rolling resistance) of the
site's profiles, and level speed where the terrain has speed caps
(:func:`planner.fields.build_fields`), into the
:class:`~planner.fields.FieldSet` kept with that terrain object. The pool's
planning threads read the same set (:func:`planner.answer.answer`): until a
location's field is built for the current version, a route it would answer
is planned by search; a field of an older version is never used, since each
version's terrain object has its own set.

With worker processes (``--workers N``) the parent builds each field on its
own read-only mapping of the version's shared block and moves it into a
shared block of its own, which every worker maps
(:class:`~dispatcher.pool.shared_terrain.SharedField`): one copy a host.

Caveat: a whole field is rebuilt after every terrain update (no repair of
just what the change can reach).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from planner.fields import DistanceField, build_fields, field_bytes, field_kinds, fields_of
from planner.landmarks import pick_landmarks
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = ["FieldKeeper", "FieldPolicy", "FieldStatus", "field_policy"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FieldPolicy:
    """Which fields to keep: the site's ``profiles``, within ``max_bytes`` (0: none).

    Beside the named places' fields, ``landmarks`` more per distinct profile
    kind at cells picked to serve landmark A* (:func:`planner.landmarks.pick_landmarks`,
    farthest from the places); built after the places' and only as the cap allows.
    """

    profiles: tuple[VehicleProfile, ...]
    max_bytes: int
    threads: int = 1
    connectivity: int = 8
    landmarks: int = 0


@dataclass(frozen=True)
class FieldStatus:
    """The fields of the current terrain version: built, still to build, left out."""

    terrain_version: str
    ready: int
    pending: int
    nbytes: int
    skipped: int
    fields: tuple[DistanceField, ...] = ()


class FieldKeeper:
    """Builds the current terrain's fields in a background thread; see the module docstring."""

    def __init__(self, policy: FieldPolicy,
                 keep: Callable[[DistanceField], DistanceField] | None = None) -> None:
        """``keep``: see :func:`planner.fields.build_fields` (a process pool shares each field)."""
        self.policy = policy
        self._keep = keep
        self._lock = threading.Lock()
        self._terrain: Terrain | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._planned = 0
        self._skipped = 0
        self._done = threading.Event()
        self._closed = False

    def follow(self, terrain: Terrain) -> None:
        """Make ``terrain`` current: stop building the last one's fields, start on its own."""
        with self._lock:
            if self._closed or (self._terrain is not None
                                and self._terrain.version == terrain.version):
                return
            self._stop.set()
            self._stop = stop = threading.Event()
            self._done = done = threading.Event()
            self._terrain = terrain
            self._planned, self._skipped = self._count(terrain)
            if self._planned == 0:
                done.set()
                return
            self._thread = threading.Thread(target=self._build, args=(terrain, stop, done),
                                            name="pitdispatch-fields", daemon=True)
            self._thread.start()

    def _count(self, terrain: Terrain) -> tuple[int, int]:
        """``(fields to build, fields the memory cap leaves out)`` for ``terrain``."""
        kinds = len(self._kinds(terrain))
        wanted = kinds * (len(terrain.locations) + self.policy.landmarks)
        fit = self.policy.max_bytes // field_bytes(terrain)
        return min(wanted, fit), max(0, wanted - fit)

    def _kinds(self, terrain: Terrain) -> list[VehicleProfile]:
        """One profile of each distinct field cost on ``terrain`` (:func:`field_kinds`: with
        speed caps, per level speed too)."""
        return field_kinds(self.policy.profiles, terrain)

    def _build(self, terrain: Terrain, stop: threading.Event, done: threading.Event) -> None:
        def progress(n: int, total: int, f: DistanceField) -> None:
            log.info("field %s of terrain %s built in %.0f ms (%d/%d, %.1f MB)",
                     f.name or f.source, terrain.version, f.build_ms, n, total, f.nbytes / 1e6)

        p = self.policy
        places = sorted(terrain.locations)
        try:
            reports = [build_fields(terrain, places, p.profiles, connectivity=p.connectivity,
                                    threads=p.threads, max_bytes=p.max_bytes,
                                    progress=progress, stop=stop, keep=self._keep)]
            for kind in self._kinds(terrain) if p.landmarks else ():
                if stop.is_set():
                    break
                cells = pick_landmarks(terrain, kind, p.landmarks,
                                       connectivity=p.connectivity, seed_points=places)
                reports.append(build_fields(terrain, cells, [kind], connectivity=p.connectivity,
                                            threads=p.threads, max_bytes=p.max_bytes,
                                            progress=progress, stop=stop, keep=self._keep))
            for source, reason in (s for r in reports for s in r.skipped):
                if reason != "stopped":
                    log.warning("no field for %s on terrain %s: %s", source, terrain.version,
                                reason)
            log.info("fields of terrain %s: %d built in %.1f s, %.0f MB", terrain.version,
                     sum(len(r.built) for r in reports), sum(r.wall_ms for r in reports) / 1e3,
                     sum(r.nbytes for r in reports) / 1e6)
        except Exception:
            log.exception("building the fields of terrain %s failed; its routes are searched",
                          terrain.version)
        finally:
            done.set()

    def status(self) -> FieldStatus:
        """What is built for the current version (all zero before :meth:`follow`)."""
        with self._lock:
            terrain, planned, skipped = self._terrain, self._planned, self._skipped
            ended = self._done.is_set()
        if terrain is None:
            return FieldStatus("", 0, 0, 0, 0)
        built = tuple(fields_of(terrain))
        pending = 0 if ended else max(0, planned - len(built))
        return FieldStatus(terrain.version, len(built), pending, sum(f.nbytes for f in built),
                           skipped, built)

    def wait(self, timeout: float) -> bool:
        """Wait until the current version's build has ended; False on timeout."""
        with self._lock:
            done = self._done
        return done.wait(timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Stop building (the field being built finishes) and wait for the thread."""
        with self._lock:
            self._closed = True
            self._stop.set()
            thread = self._thread
        if thread is not None:
            thread.join(timeout)


def field_policy(profiles: Sequence[VehicleProfile], memory_mb: float, *, threads: int = 1,
                 landmarks: int = 0) -> FieldPolicy:
    """The policy of a site's profiles, ``[planner] field_memory_mb`` and ``landmarks``."""
    return FieldPolicy(tuple(profiles), int(memory_mb * 1e6), threads=max(1, threads),
                       landmarks=max(0, landmarks))
