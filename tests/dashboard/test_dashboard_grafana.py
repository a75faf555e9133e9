"""deploy/grafana/pitdispatch.json and deploy/prometheus.yml against the real /metrics."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import httpx

from dispatcher.metrics import METRIC_NAMES, DispatcherMetrics
from dispatcher.protocol import ErrorCode

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"

PROMQL_FUNCTIONS = {"rate", "irate", "increase", "sum", "max", "min", "avg", "count",
                    "histogram_quantile", "label_values", "topk", "clamp_min", "delta"}
PROMQL_KEYWORDS = {"by", "without", "and", "or", "unless", "on", "ignoring", "group_left",
                   "group_right", "bool", "offset"}
_TOKEN = re.compile(r"\d+(?:\.\d+)?(?:e[+-]?\d+)?|[A-Za-z_:][A-Za-z0-9_:]*|\S")


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression reads (labels, ranges, functions stripped).

    Raises AssertionError for a function this test does not know, so a typo in a
    function name is not taken for a metric.
    """
    e = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # label values
    e = re.sub(r"\{[^}]*\}", " ", e)  # label matchers
    e = re.sub(r"\[[^\]]*\]", " ", e)  # range selectors
    e = re.sub(r"\b(by|without|on|ignoring)\s*\([^)]*\)", " ", e)  # grouping labels
    label_values = re.fullmatch(r"\s*label_values\(\s*([A-Za-z_:][\w:]*)\s*,\s*\w+\s*\)\s*", e)
    if label_values:
        return {label_values.group(1)}
    tokens = _TOKEN.findall(e)
    names: set[str] = set()
    for i, tok in enumerate(tokens):
        if not re.fullmatch(r"[A-Za-z_:][A-Za-z0-9_:]*", tok) or tok in PROMQL_KEYWORDS:
            continue
        if i + 1 < len(tokens) and tokens[i + 1] == "(":
            assert tok in PROMQL_FUNCTIONS, f"unknown PromQL function {tok!r} in {expr!r}"
            continue
        names.add(tok)
    return names


def test_metric_names_parser() -> None:
    assert metric_names('sum by (le) (rate(a_bucket{x=~"$d"}[$__rate_interval]))') == {"a_bucket"}
    assert metric_names("process_resident_memory_bytes{job=\"p\"} / 1e9") == {
        "process_resident_memory_bytes"}
    assert metric_names("label_values(pitdispatch_workers, dispatcher)") == {"pitdispatch_workers"}


def exprs(dashboard: dict[str, Any]) -> list[str]:
    out = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    for var in dashboard["templating"]["list"]:
        if var["type"] == "query":
            q = var["query"]
            out.append(q["query"] if isinstance(q, dict) else q)
    return out


def exposed_names(text: str) -> set[str]:
    return {re.split(r"[{\s]", line, maxsplit=1)[0] for line in text.splitlines()
            if line and not line.startswith("#")}


def test_every_metric_in_the_grafana_dashboard_is_served() -> None:
    dashboard = json.loads((DEPLOY / "grafana" / "pitdispatch.json").read_text())
    assert dashboard["uid"] == "pitdispatch" and dashboard["panels"]
    m = DispatcherMetrics("dispatcher-1")  # with the process_* collector, as served
    m.request("route", "ok")
    m.plan_done(4.0, 120)
    m.plan_done(0.2, 0, "field", 0.0)
    m.set_fields(3, 1, 0, 2_000_000)
    m.e2e(6.0)
    m.cache(hit=True)
    m.cache(hit=False)
    m.route_published()
    m.error(ErrorCode.UNREACHABLE)
    with m.serve_http(0, "127.0.0.1") as server:
        text = httpx.get(server.url, timeout=10).text
    served = exposed_names(text)
    assert "pitdispatch_plan_seconds_bucket" in served  # the parse sees histogram series
    used: set[str] = set()
    for expr in exprs(dashboard):
        names = metric_names(expr)
        assert names, f"no metric in {expr!r}"
        missing = names - served
        assert not missing, f"{expr!r} reads {sorted(missing)}, not in the dispatcher's /metrics"
        used |= names
    # and the dashboard shows every family the dispatcher exports
    for family in METRIC_NAMES:
        assert any(u == family or u.startswith(family + "_") for u in used), family


def test_panels_do_not_overlap_and_units_match_the_histograms() -> None:
    dashboard = json.loads((DEPLOY / "grafana" / "pitdispatch.json").read_text())
    panels = dashboard["panels"]
    assert len({p["id"] for p in panels}) == len(panels), "panel ids must be unique"
    cells: dict[tuple[int, int], str] = {}
    for p in panels:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["w"] > 0 and g["x"] + g["w"] <= 24, p["title"]
        for x in range(g["x"], g["x"] + g["w"]):
            for y in range(g["y"], g["y"] + g["h"]):
                assert (x, y) not in cells, f"{p['title']!r} overlaps {cells[(x, y)]!r}"
                cells[(x, y)] = p["title"]
    units = {"pitdispatch_route_gap_pct_bucket": "percent",  # buckets in %, not seconds
             "pitdispatch_plan_seconds_bucket": "s", "pitdispatch_e2e_seconds_bucket": "s"}
    checked = set()
    for p in panels:
        for t in p.get("targets", []):
            for name in metric_names(t["expr"]) & set(units):
                assert p["fieldConfig"]["defaults"]["unit"] == units[name], (p["title"], name)
                checked.add(name)
    assert checked == set(units)


def test_prometheus_scrapes_the_dispatcher_on_loopback() -> None:
    text = (DEPLOY / "prometheus.yml").read_text()
    assert re.search(r"^\s*- job_name:\s*pitdispatch\s*$", text, re.M)
    assert re.search(r"^\s*metrics_path:\s*/metrics\s*$", text, re.M)
    targets = re.findall(r'targets:\s*\[([^\]]*)\]', text)
    assert targets == ['"127.0.0.1:9464"']
    dashboard = json.loads((DEPLOY / "grafana" / "pitdispatch.json").read_text())
    jobs = set(re.findall(r'job="([^"]+)"', json.dumps(dashboard).replace('\\"', '"')))
    assert jobs == {"pitdispatch"}  # the panels' job label is the scrape job
