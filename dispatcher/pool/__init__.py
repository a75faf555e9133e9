"""Planner pools: run :func:`planner.plan` for :class:`PlanJob`\\ s off the caller's thread.

::

    PlannerPool             submit(job, done) / set_terrain / in_flight / close
    ├── ThreadPool          threads of the server process (the default, ``--workers 0``)
    └── ProcessPool         worker processes over one shared-memory terrain (``--workers N``)

The rules every pool keeps are in :mod:`dispatcher.pool.base`.
"""

from dispatcher.pool.base import PlanJob, PlannerPool, PlanOutcome, warm_kernels
from dispatcher.pool.processes import ProcessPool
from dispatcher.pool.threads import ThreadPool

__all__ = ["PlanJob", "PlanOutcome", "PlannerPool", "ProcessPool", "ThreadPool", "warm_kernels"]
