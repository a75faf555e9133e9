"""The compiled kernels and the same code run as plain Python (NUMBA_DISABLE_JIT=1) agree.

Run as a script, this file prints the plans of :func:`compute` as JSON; the test
runs it in a subprocess with the JIT disabled and compares with the same plans
computed here with the JIT.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

from planner import PlanOptions, Terrain, plan

REPO = Path(__file__).resolve().parents[2]
SEED = 7

CONFIGS: list[tuple[str, float | str | None, str, int]] = [
    ("exact", None, "eq7", 8),
    ("exact", None, "eq7", 4),
    ("astar", 0.0, "eq7", 8),
    ("astar", 0.5, "eq7", 8),
    ("astar", "dynamic", "eq7", 8),
    ("astar", None, "elevation", 4),
    ("bidirectional", None, "eq7", 8),
    ("bidirectional", 0.7, "eq7", 4),
    ("bidirectional", None, "elevation", 8),
    ("improved", None, "eq7", 8),
    ("improved", 0.7, "eq7", 8),
    ("improved", 1.0, "eq7", 4),
]


def terrain() -> Terrain:
    rng = np.random.default_rng(SEED)
    z = ndimage.gaussian_filter(rng.normal(size=(20, 20)), 1.5) * 2.5
    blocked = rng.random((20, 20)) < 0.12
    return Terrain(z, blocked=blocked, cell_x=2.0, cell_y=3.0)


def compute() -> list[dict[str, object]]:
    t = terrain()
    rng = np.random.default_rng(SEED + 1)
    rows, cols = np.nonzero(~t.blocked)
    free = list(zip(cols.tolist(), rows.tolist(), strict=True))
    out: list[dict[str, object]] = []
    for _ in range(6):
        i, j = rng.choice(len(free), size=2, replace=False)
        start, goal = free[int(i)], free[int(j)]
        for algorithm, alpha, heuristic, conn in CONFIGS:
            options = PlanOptions(algorithm=algorithm, alpha=alpha,  # type: ignore[arg-type]
                                  heuristic=heuristic, connectivity=conn)  # type: ignore[arg-type]
            row: dict[str, object] = {"start": list(start), "goal": list(goal),
                                      "config": [algorithm, alpha, heuristic, conn]}
            try:
                r = plan(t, start, goal, options=options)
            except Exception as exc:
                row["error"] = getattr(exc, "code", type(exc).__name__)
            else:
                row.update(cells=[list(c) for c in r.cells], cost=r.cost,
                           nodes_expanded=r.nodes_expanded)
            out.append(row)
    return out


def test_pure_python_kernels_match_jit() -> None:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve())], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["jit_disabled"] is True  # the subprocess really ran plain Python
    nojit = report["plans"]
    jit = compute()
    assert len(nojit) == len(jit) == 6 * len(CONFIGS)
    found = 0
    for a, b in zip(nojit, jit, strict=True):
        assert a["config"] == b["config"] and a["start"] == b["start"], (a, b)
        label = (a["config"], a["start"], a["goal"])
        assert a.get("error") == b.get("error"), label
        if "error" in a:
            continue
        found += 1
        assert a["cells"] == b["cells"], label
        assert a["nodes_expanded"] == b["nodes_expanded"], label
        assert math.isclose(a["cost"], b["cost"], rel_tol=1e-12), label  # type: ignore[arg-type]
    assert found >= len(jit) // 2  # mostly real searches, not refusals


if __name__ == "__main__":
    from numba.core import config

    print(json.dumps({"jit_disabled": bool(config.DISABLE_JIT), "plans": compute()}))
