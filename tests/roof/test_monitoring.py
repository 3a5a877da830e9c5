"""The `monitoring` compose profile: Prometheus scrapes every service, the Grafana dashboard asks for real metrics."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from dexmode.compose import COMPOSE_FILE, load_compose, profiled_services
from dexmode.launcher import Launcher, LaunchError

ROOT = Path(__file__).resolve().parents[2]
MONITORING = ROOT / "deploy" / "monitoring"
DASHBOARD = MONITORING / "dashboards" / "dexmode.json"
SCRAPED = {"robot_gateway": 8080, "vla_server": 9101, "copilot_server": 9102, "teleop_gateway": 8090}
"""Compose service -> the port its /metrics is on."""


def exposed(families: object) -> set[str]:
    """The sample names Prometheus stores for these metric families (counter ``_total``, histogram ``_bucket`` ...)."""
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"), "summary": ("_sum", "_count")}
    names: set[str] = set()
    for fam in families:  # type: ignore[attr-defined]
        names.update(fam.name + s for s in suffixes.get(fam.type, ("",)))
        names.update(s.name for s in fam.samples)
    return names


def gateway_names() -> set[str]:
    """What a real gateway (null backend, one short episode) exports on /metrics."""
    from fastapi.testclient import TestClient

    from services.robot_gateway.api import create_app
    from services.robot_gateway.backends import make_backend
    from services.robot_gateway.config import EpisodeSpec, GatewayConfig
    from services.robot_gateway.core import GatewayCore

    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"))
    core.start()
    try:
        loop_id = core.create_episode(EpisodeSpec(task="idle", mode="teleop", max_steps=5))["id"]
        core.stop_episode(loop_id)
        with TestClient(create_app(core)) as c:
            return exposed(text_string_to_metric_families(c.get("/metrics").text))
    finally:
        core.shutdown()


def server_names() -> set[str]:
    """The metrics the VLA and copilot servers declare (their engines and the shared gRPC interceptors)."""
    import prometheus_client

    import services.common.grpc_server.interceptors  # noqa: F401
    import services.copilot_server.engine  # noqa: F401
    import services.vla_server.engine  # noqa: F401

    return exposed(prometheus_client.REGISTRY.collect())


def teleop_names() -> set[str]:
    from services.teleop_gateway.app import render_metrics

    core = SimpleNamespace(station=None, counters=dict.fromkeys(("readings", "forwarded", "errors", "refused",
                           "dropped"), 0), ticks=0, link=SimpleNamespace(state="down"))  # fmt: skip
    return exposed(text_string_to_metric_families(render_metrics(core)))  # type: ignore[arg-type]


def dashboard_exprs() -> list[str]:
    doc = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in doc["panels"] for t in p.get("targets", [])]
    return exprs + [v["definition"] for v in doc["templating"]["list"] if v.get("type") == "query"]


def test_every_metric_the_dashboard_asks_for_is_exported() -> None:
    exprs = dashboard_exprs()
    assert len(exprs) >= 8 and all(re.search(r"\bdexmode_", e) for e in exprs), exprs
    used = {m for e in exprs for m in re.findall(r"\b(dexmode_[a-z0-9_]+)", e)}
    known = gateway_names() | server_names() | teleop_names()
    assert not used - known, f"the dashboard asks for metrics no service exports: {sorted(used - known)}"
    # tick rate, overruns, chunk latency, queue depth, copilot engagement, episode-log lag
    assert {"dexmode_gateway_ticks_total", "dexmode_gateway_overruns_total", "dexmode_vla_queue_depth",
            "dexmode_gateway_chunk_latency_seconds_bucket", "dexmode_gateway_copilot_ticks_total",
            "dexmode_gateway_eplog_pending_records"} <= used  # fmt: skip


def test_the_servers_metrics_follow_the_conventions() -> None:
    """Namespaced, base units (seconds, not ms), ``_total`` counters; the autoscaler's gauge is still there."""
    ours = {n for n in server_names() if not n.startswith(("process_", "python_"))}
    assert ours and all(n.startswith("dexmode_") for n in ours), sorted(ours)
    assert not [n for n in ours if re.search(r"_(ms|p50|p99)(_|$)", n)]
    assert "dexmode_vla_queue_depth" in ours  # deploy/k8s scales the VLA servers on it


def test_the_dashboard_is_grafana_json_on_the_provisioned_datasource() -> None:
    doc = json.loads(DASHBOARD.read_text())
    uid = yaml.safe_load((MONITORING / "grafana" / "datasources.yml").read_text())["datasources"][0]["uid"]
    assert doc["uid"] and doc["title"] and doc["schemaVersion"] >= 36
    ids = [p["id"] for p in doc["panels"]]
    assert len(ids) == len(set(ids))
    for p in doc["panels"]:
        assert p["datasource"]["uid"] == uid and p["targets"] and p["gridPos"]["w"] > 0, p["title"]
        assert all(t["refId"] and t["datasource"]["uid"] == uid for t in p["targets"]), p["title"]
    provider = yaml.safe_load((MONITORING / "grafana" / "dashboards.yml").read_text())["providers"][0]
    grafana = yaml.safe_load(COMPOSE_FILE.read_text())["services"]["grafana"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in grafana["volumes"]}
    assert (ROOT / mounts[provider["options"]["path"]] / DASHBOARD.name).is_file()


def test_prometheus_scrapes_every_service_where_compose_serves_its_metrics() -> None:
    config = yaml.safe_load((MONITORING / "prometheus.yml").read_text())
    targets: dict[str, int] = {}
    for job in config["scrape_configs"]:
        assert job.get("metrics_path", "/metrics") == "/metrics", job["job_name"]
        for sc in job.get("static_configs", []):
            targets.update((h, int(p)) for h, p in (t.rsplit(":", 1) for t in sc["targets"]))
        for sd in job.get("dns_sd_configs", []):  # every replica of a scaled service
            targets.update((name, int(sd["port"])) for name in sd["names"])
    assert targets == SCRAPED
    specs = load_compose(env={})
    for name, port in SCRAPED.items():
        cmd = specs[name].command
        flag = "--metrics-port" if "--metrics-port" in cmd else "--port"
        assert cmd[cmd.index(flag) + 1] == str(port), (name, cmd)
    prometheus = yaml.safe_load(COMPOSE_FILE.read_text())["services"]["prometheus"]
    source, dest = prometheus["volumes"][0].split(":")[:2]
    assert (ROOT / source).resolve() == MONITORING / "prometheus.yml"
    assert f"--config.file={dest}" in prometheus["command"]


def test_the_profile_leaves_the_default_fleet_and_dexmode_up_alone(tmp_path: Path) -> None:
    assert profiled_services() == {"prometheus": ("monitoring",), "grafana": ("monitoring",)}
    default = set(load_compose(env={}))
    assert default == {"redis", "vla_server", "copilot_server", "robot_gateway", "teleop_gateway"}
    assert set(load_compose(env={}, profiles=["monitoring"])) == default | {"prometheus", "grafana"}
    with pytest.raises(LaunchError, match="docker compose --profile monitoring up"):
        Launcher(only=["grafana"], log_dir=tmp_path).start()


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose (Debian package) not installed")
def test_docker_compose_config_validates_with_the_profile() -> None:
    env = {**os.environ, "REDIS_PASSWORD": "test-only"}
    subprocess.run(["docker-compose", "-f", str(COMPOSE_FILE), "--profile", "monitoring", "config", "-q"],
                   check=True, env=env, timeout=60)  # fmt: skip
