"""Helpers shared by the benchmarks: the environment, timing, and Markdown tables.

Deliberately free of ``planner`` imports: a benchmark script named after a
package (``bench/planner.py``) imports this module before it can import the
package (see the top of that script).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import importlib
import json
import logging
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("bench")

__all__ = [
    "environment",
    "fmt",
    "fmt_ms",
    "md_table",
    "median",
    "time_calls",
]

REPO = Path(__file__).resolve().parents[1]


def _version(module: str) -> str:
    try:
        return str(importlib.import_module(module).__version__)
    except ImportError:
        return "not installed"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _command(args: Sequence[str]) -> str:
    try:
        out = subprocess.run(list(args), capture_output=True, text=True, timeout=10, cwd=REPO)
    except (OSError, subprocess.SubprocessError):
        return "unavailable"
    if out.returncode != 0 or not out.stdout.strip():
        return "unavailable"
    return out.stdout.strip().splitlines()[0]


def environment() -> dict[str, Any]:
    """What the numbers were measured on: versions, CPU, core count, load, date, commit."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {
        "date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "numpy": _version("numpy"),
        "numba": _version("numba"),
        "scipy": _version("scipy"),
        "networkx": _version("networkx"),
        "skimage": _version("skimage"),
        "gcc": _command(["gcc", "--version"]),
        "cpu": _cpu_model(),
        "nproc": os.cpu_count(),
        "loadavg_at_start": [round(v, 2) for v in load],
        "git_commit": _command(["git", "rev-parse", "--short", "HEAD"]),
        "executable": sys.executable,
    }


def print_environment(env: dict[str, Any]) -> None:
    """Print ``env`` (from :func:`environment`) at the start of a run."""
    print("environment:")
    for k, v in env.items():
        print(f"  {k}: {v}")


def render_again(json_path: Path, md_path: Path, write_report: Callable[[Any, Path], None],
                 prepare: Callable[[dict[str, Any]], None] | None = None) -> int:
    """Rewrite a report from its saved JSON (``--render``): ``prepare`` it, then write ``md_path``.

    Returns the exit status 0, for a benchmark's ``main``.
    """
    res: dict[str, Any] = json.loads(json_path.read_text())
    md_path.parent.mkdir(parents=True, exist_ok=True)
    if prepare is not None:
        prepare(res)
    write_report(res, md_path)
    log.info("rewrote %s from %s", md_path, json_path)
    return 0


def write_results(res: dict[str, Any], out: Path, name: str,
                  write_report: Callable[[Any, Path], None]) -> int:
    """Write ``out/NAME.json`` and ``out/NAME.md``, print the report; exit status 0.

    The counterpart of :func:`render_again`, which rebuilds the report from that JSON.
    """
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / f"{name}.md", out / f"{name}.json"
    js.write_text(json.dumps(res, indent=1, default=jsonable))
    write_report(res, md)
    print(md.read_text())
    log.info("wrote %s and %s", md, js)
    return 0


def section_main(argv: Sequence[str] | None, name: str, doc: str | None, *,
                 run: Callable[[argparse.Namespace, Path], Any],
                 write_report: Callable[[Any, Path], None],
                 add_args: Callable[[argparse.ArgumentParser], None],
                 settle_args: Callable[[argparse.Namespace], None],
                 reps_help: str = "timed repetitions (default 5)",
                 seed_help: str = "synthetic pit seed") -> int:
    """``python -m bench.NAME``: a section of ``bench.planner`` run on its own.

    The common flags (``--quick``, ``--reps``, ``--out``, ``--seed``) and the
    section's own (``add_args``), then ``run`` in a temporary directory and
    NAME.json and NAME.md in ``--out`` (``bench/results``, ``quick`` with --quick).
    """
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    ap = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: a 500² pit, 2 repetitions")
    ap.add_argument("--reps", type=int, default=None, help=reps_help)
    ap.add_argument("--out", type=Path, default=None, help="output directory")
    ap.add_argument("--seed", type=int, default=0, help=seed_help)
    add_args(ap)
    args = ap.parse_args(argv)
    args.reps = args.reps or (2 if args.quick else 5)
    results = Path(__file__).resolve().parent / "results"
    args.out = args.out or (results / "quick" if args.quick else results)
    settle_args(args)
    env = environment()
    print_environment(env)
    with tempfile.TemporaryDirectory(prefix=f"bench_{name}_") as d:
        res: dict[str, Any] = {"env": env, name: run(args, Path(d))}
    res["settings"] = {
        "command": " ".join([".venv/bin/python", "-m", f"bench.{name}",
                             *(sys.argv[1:] if argv is None else argv)]),
        "loadavg_at_end": [round(v, 2) for v in os.getloadavg()]}
    return write_results(res, args.out, name, write_report)


def write_section_report(res: dict[str, Any], path: Path, title: str,
                         section: Sequence[str]) -> None:
    """A standalone section's report: the title, the command and load, the environment,
    then ``section``'s lines."""
    head = [f"# {title}", "",
            f"`{res['settings']['command']}`, {res['env'].get('date_utc', '')} UTC, on a "
            f"shared 2-core machine (load average {res['env'].get('loadavg_at_start')} at the "
            f"start, {res['settings']['loadavg_at_end']} at the end).", ""]
    path.write_text("\n".join([*head, *environment_section(res["env"]), "", *section]) + "\n")


def median(values: Iterable[float]) -> float:
    vals = list(values)
    return statistics.median(vals) if vals else math.nan


def time_calls(fn: Callable[[], Any], reps: int, *, warmup: int = 1,
               collect: bool = True) -> tuple[list[float], Any]:
    """Call ``fn`` ``warmup`` times untimed, then ``reps`` times timed (GC off while timing).

    ``collect`` runs ``gc.collect()`` first; callers timing thousands of tiny
    batches turn it off and collect now and then themselves. Returns the wall
    times in seconds and the last return value.
    """
    result = None
    for _ in range(warmup):
        result = fn()
    times: list[float] = []
    if collect:
        gc.collect()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(reps):
            t0 = time.perf_counter()
            result = fn()
            times.append(time.perf_counter() - t0)
    finally:
        if was_enabled:
            gc.enable()
    return times, result


def fmt(value: Any, spec: str = ".3g", *, missing: str = "—") -> str:
    """Format a number for a table; ``None``/NaN become ``missing``."""
    if value is None:
        return missing
    if isinstance(value, str):
        return value
    if isinstance(value, float) and not math.isfinite(value):
        return missing if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return format(value, spec)


def fmt_ms(value: Any, *, missing: str = "—") -> str:
    """Milliseconds with three significant digits, never in exponent notation."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return missing
    v = float(value)
    if abs(v) >= 100:
        return f"{v:,.0f}"
    return f"{v:.3g}" if abs(v) >= 1e-3 else f"{v:.2e}"


def md_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table; numbers right-aligned."""
    rows = [[str(c) for c in r] for r in rows]

    def numeric(cell: str) -> bool:
        tokens = cell.replace(",", "").replace("—", "").replace("`", "").split()
        if not tokens:
            return True
        if len(tokens) > 2:  # a number and at most a unit
            return False
        try:
            float(tokens[0])
        except ValueError:
            return False
        return True

    right = [i > 0 and any(r[i] not in ("", "—") for r in rows if i < len(r))
             and all(numeric(r[i]) for r in rows if i < len(r)) for i in range(len(headers))]
    head = "| " + " | ".join(headers) + " |"
    align = "|" + "|".join("---:" if r else "---" for r in right) + "|"
    body = ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join([head, align, *body])


def jsonable(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays and paths."""
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def environment_section(env: dict[str, Any]) -> list[str]:
    """The ``## Environment`` section of a benchmark report, as Markdown lines."""
    rows = [[k, f"`{v}`" if k == "executable" else v] for k, v in env.items()]
    return ["## Environment", "", md_table(["item", "value"], rows), ""]
