"""A time budget counts search time only: a first call's compile time does not use it up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import json, time
import numpy as np
from planner import PlanOptions, Terrain, plan
t = Terrain(np.zeros((30, 30)))
t0 = time.perf_counter()
r = plan(t, (0, 0), (29, 29), options=PlanOptions(algorithm="exact", max_time_s=0.05))
print(json.dumps({"first_call_s": time.perf_counter() - t0, "cells": len(r.cells)}))
"""


def test_cold_compile_does_not_count_against_the_time_budget(tmp_path: Path) -> None:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    data = json.loads(out.stdout.strip().splitlines()[-1])
    assert data["first_call_s"] > 0.05  # the compile really took longer than the budget
    assert data["cells"] == 30
