"""deploy/prometheus and deploy/grafana, checked without Docker: the scrape config reaches
the compose services on the port they serve metrics on, and every metric and label the
Grafana dashboard asks for is one the project exports (read from a real agent's and a real
service's readings and from the histograms)."""

from __future__ import annotations

import json
import re

import pytest
import yaml
from test_deploy_compose import COMPOSE, DEPLOY, load_compose

from common import metrics
from common.messages import Status
from robot_agent.agent import AgentMetrics
from robot_agent.telemetry import GoalTally, agent_readings

PROMETHEUS = DEPLOY / "prometheus" / "prometheus.yml"
GRAFANA = DEPLOY / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "sacplanner-fleet.json"
METRIC = re.compile(r"\bsacp_[a-z_]+\b")
BY = re.compile(r"\bby \(([^)]*)\)")
PROMETHEUS_LABELS = {"le", "instance", "job", "compose_service"}

# A worker's health answer, as services.worker.PipelineWorker.health gives it.
WORKER_HEALTH = {
    "service": "worker",
    "instance": "w0",
    "serving": True,
    "robots": ["r1"],
    "uptime_s": 1.0,
    "processed": 10,
    "rejected": {"scan:ranges": 1},
    "dropped_stale": 0,
    "dropped_late": 0,
    "refused": 0,
    "owned": ["r1"],
    "workers": ["w0"],
    "pid": 1,
    "admission": {"admitted": 1, "capacity": 20, "cost_ms": 3.0},
}


def exported() -> dict[str, set[str]]:
    """Every metric name the project exports (with the suffixes Prometheus adds) -> labels."""
    names: dict[str, set[str]] = {}
    tally = GoalTally()
    tally.note(Status(robot_id="r1", stamp=0.0, state="goal_reached", goal_id=1,
                      goal_outcome="reached", recoveries=1))  # fmt: skip
    readings = [
        *agent_readings("r1", AgentMetrics(), "driving", "driving", tally),
        *metrics.service_readings(WORKER_HEALTH),
    ]
    for r in readings:
        suffixes = ("_total",) if r.kind == "counter" else ("",)
        for suffix in suffixes:
            names.setdefault(r.name + suffix, set()).update(r.labels)
    for histogram in (metrics.ROUND_TRIP, metrics.STAGE, metrics.HOP, metrics.BATCH_SIZE):
        for suffix in ("_bucket", "_count", "_sum"):
            names[histogram._name + suffix] = set(histogram._labelnames) | {"le"}
    return names


def dashboard_queries() -> list[str]:
    board = json.loads(DASHBOARD.read_text())
    return [t["expr"] for p in board["panels"] for t in p.get("targets", [])]


def test_every_metric_and_label_on_the_dashboard_is_exported():
    names = exported()
    queries = dashboard_queries()
    assert len(queries) >= 15
    for query in queries:
        used = METRIC.findall(query)
        assert used, query
        for name in used:
            assert name in names, f"{name} is not exported ({query})"
        labels = set().union(*(names[n] for n in used)) | PROMETHEUS_LABELS
        for group in BY.findall(query):
            for label in (part.strip() for part in group.split(",")):
                assert label in labels, f"{label} is no label of {used} ({query})"


def test_the_dashboard_reads_the_provisioned_prometheus():
    board = json.loads(DASHBOARD.read_text())
    source = yaml.safe_load((GRAFANA / "provisioning/datasources/prometheus.yml").read_text())
    (datasource,) = source["datasources"]
    uids = {p["datasource"]["uid"] for p in board["panels"] if "datasource" in p}
    assert uids == {datasource["uid"]}
    assert datasource["url"] == "http://prometheus:9090"


@pytest.fixture(scope="module")
def compose():
    return load_compose(COMPOSE, env={})


def test_prometheus_scrapes_each_sacplanner_service_where_it_serves_metrics(compose):
    config = yaml.safe_load(PROMETHEUS.read_text())
    (job,) = config["scrape_configs"]
    (dns,) = job["dns_sd_configs"]
    sacplanner = {
        name for name, s in compose["services"].items()
        if s.get("image", "").startswith("${SACP_IMAGE") or "sacplanner" in s.get("image", "")
    }  # fmt: skip
    sacplanner.discard("router")  # the router's figures are its process's only: not scraped
    assert set(dns["names"]) == sacplanner
    for name in sacplanner:
        env = compose["services"][name]["environment"]
        assert int(env["SACP_METRICS__PORT"]) == dns["port"], name
        assert env["SACP_METRICS__ADDR"] == "0.0.0.0", name  # reachable on `edge`
    assert "edge" in compose["services"]["prometheus"]["networks"]


def test_the_monitoring_files_are_mounted_from_deploy(compose):
    binds = [
        (DEPLOY / v["source"]).resolve()
        for name in ("prometheus", "grafana")
        for v in compose["services"][name]["volumes"]
        if isinstance(v, dict) and v["type"] == "bind"
    ]
    assert all(source.exists() for source in binds), binds
    assert PROMETHEUS.resolve() in binds and DASHBOARD.parent.resolve() in binds
    assert (GRAFANA / "provisioning").resolve() in binds
    named = {v.split(":")[0] for n in ("prometheus", "grafana")
             for v in compose["services"][n]["volumes"] if isinstance(v, str)}  # fmt: skip
    assert named == set(compose["volumes"]), "their data: named volumes"
    for name in ("prometheus", "grafana"):
        image = compose["services"][name]["image"]
        assert re.fullmatch(r"(prom/prometheus|grafana/grafana):v?\d+\.\d+\.\d+", image), image
