"""An operator cancels a task under way in a shift: the sim truck stops where it is, drops
the task and works on; the shift's report counts no load for it.

A real dispatcher on the in-memory bus (``dispatcher.server.in_process``), three sim
trucks in virtual time, and an operator session on the same network that cancels the
task truck-1 is on a quarter of an hour in. Which leg the truck is on when the cancel
lands depends on wall time, so the test asserts relations, not numbers.
"""

from __future__ import annotations

import threading

from dispatcher.client import ConsoleClient
from dispatcher.protocol import ErrorCode, Keys
from dispatcher.server import in_process
from dispatcher.site import Site
from dispatcher.transport import InMemoryBus
from fleet_sim.config import ShiftPlan, trucks_from_site
from fleet_sim.link import BusLink
from fleet_sim.model import Simulation

WAIT_S = 60.0


def test_a_task_cancelled_under_way_stops_its_truck_which_works_on(demo_site: Site) -> None:
    keys = Keys("mine", demo_site.name)
    plan = ShiftPlan.from_mapping(demo_site.shift, list(demo_site.terrain.locations))
    answers: list[object] = []
    with in_process(demo_site) as bus:
        assert isinstance(bus, InMemoryBus)
        operator = ConsoleClient(bus.connect(), keys, timeout_s=WAIT_S)
        sim = Simulation(trucks_from_site(demo_site, 3), plan,
                         BusLink(bus, keys, periodic_states=False), seed=1)
        acted = threading.Event()
        cancelled_at = [0.0]

        def progress(now: float) -> None:  # the driver thread: the operator acts at 900 s
            truck = sim.fleet.trucks["truck-1"]
            if now >= 900.0 and not acted.is_set() and truck.task_id is not None:
                acted.set()
                cancelled_at[0] = now
                answers.append(operator.cancel(truck.task_id, "test"))

        res = sim.run(2 * 3600, progress=progress)
        operator.bus.close()
    assert acted.is_set()
    (status,) = answers
    assert status.status == "failed" and status.error.code == ErrorCode.CANCELLED  # type: ignore[attr-defined]
    task_id = status.task_id  # type: ignore[attr-defined]
    assert [(t, k) for t, k, _ in res.cancelled] == [("truck-1", task_id)]
    (_, _, stopped_at) = res.cancelled[0]
    assert stopped_at >= cancelled_at[0]
    assert task_id not in {d.task_id for d in res.dumps}  # no load delivered for it
    # the truck was not stranded: it delivered own loads after the cancel
    assert any(d.truck_id == "truck-1" and d.depart_s >= stopped_at for d in res.dumps)
    rep = res.report()
    assert rep["fleet"]["cancelled_tasks"] == 1 and rep["fleet"]["failed_tasks"] == 1
    assert rep["fleet"]["tonnes"] == len(res.dumps) * 220.0
