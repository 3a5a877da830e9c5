"""``/metrics`` of a real gateway (null backend): Prometheus conventions, and counters that outlive episodes."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from services.robot_gateway.api import create_app
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.sinks import MemorySink
from services.robot_gateway.stats import Histogram

from .conftest import ScriptedPolicy, wait_until

ROBOT = "robot7"
Scrape = dict[tuple[str, tuple[tuple[str, str], ...]], float]
"""(sample name, sorted labels) -> value."""


def scrape(client: TestClient) -> tuple[Scrape, dict[str, str]]:
    """Every sample of ``/metrics``, and each family's type."""
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    samples: Scrape = {}
    types: dict[str, str] = {}
    for fam in text_string_to_metric_families(r.text):
        types[fam.name] = fam.type
        for s in fam.samples:
            samples[s.name, tuple(sorted(s.labels.items()))] = s.value
    return samples, types


def value(samples: Scrape, name: str, **labels: str) -> float:
    return samples[name, tuple(sorted({"robot": ROBOT, **labels}.items()))]


def run_episode(client: TestClient, steps: int) -> dict[str, Any]:
    r = client.post("/v1/episodes", json={"task": "tabletop_pick", "instruction": "pick", "max_steps": steps})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    return wait_until(lambda: (e := client.get(f"/v1/episodes/{eid}").json())["status"] == "completed" and e)  # type: ignore[return-value]


@pytest.fixture
def client() -> Iterator[TestClient]:
    core = GatewayCore(GatewayConfig(backend="null", robot_id=ROBOT), make_backend("null", clock="realtime"),
                       make_infer=lambda spec: ScriptedPolicy(horizon=10))  # fmt: skip
    core.start()
    with TestClient(create_app(core)) as c:
        yield c
    core.shutdown()


def test_counters_and_histograms_add_up_across_episodes(client: TestClient) -> None:
    run_episode(client, 20)
    first, types = scrape(client)
    second_episode = run_episode(client, 30)
    second, _ = scrape(client)

    # Conventions: base units, no percentiles or rates, `_total` counters, a robot label on every series.
    for name, labels in second:
        assert not re.search(r"_(ms|p50|p99|hz)(_|$)", name), name
        assert dict(labels).get("robot") == ROBOT, (name, labels)
    assert {n for n, t in types.items() if t == "histogram"} == {
        "dexmode_gateway_tick_seconds", "dexmode_gateway_chunk_latency_seconds"}  # fmt: skip
    for name, kind in types.items():
        if kind == "counter":
            assert all(s.endswith("_total") for s, _ in second if s.startswith(name)), name

    # Counters only grow, and count both episodes; the episode's own summary stays per episode.
    for key, v in first.items():
        if types.get(key[0].removesuffix("_total")) == "counter":
            assert second[key] >= v, key
    assert value(first, "dexmode_gateway_ticks_total") == 20
    assert value(second, "dexmode_gateway_ticks_total") == 50
    assert second_episode["metrics"]["ticks"] == 30 and "tick_ms_p99" in second_episode["metrics"]
    assert value(second, "dexmode_gateway_episodes_total", status="completed") == 2
    assert value(second, "dexmode_gateway_events_total", kind="start") == 2
    sources = sum(v for (n, labels), v in second.items() if n == "dexmode_gateway_hand_source_ticks_total")
    assert sources == 2 * 50  # two hands a tick
    ok = value(second, "dexmode_gateway_chunk_requests_total", outcome="ok")
    assert ok > value(first, "dexmode_gateway_chunk_requests_total", outcome="ok") > 0
    assert value(second, "dexmode_gateway_episode_active") == 0 and value(second, "dexmode_gateway_estop") == 0

    # Histograms: cumulative buckets up to +Inf, whose count is the number of observations.
    for hist, count in (("dexmode_gateway_tick_seconds", 50), ("dexmode_gateway_chunk_latency_seconds", ok)):
        buckets = sorted(((float(dict(lb)["le"]), v) for (n, lb), v in second.items() if n == f"{hist}_bucket"))
        assert len(buckets) >= 5 and buckets[-1][0] == float("inf")
        assert [v for _, v in buckets] == sorted(v for _, v in buckets)
        assert buckets[-1][1] == value(second, f"{hist}_count") == count
        assert value(second, f"{hist}_sum") >= 0


def test_a_value_on_a_bound_counts_in_that_bucket() -> None:
    h = Histogram((0.001, 0.01))
    for v in (0.0005, 0.001, 0.002, 0.01, 0.5):
        h.observe(v)
    buckets, total = h.cumulative()
    assert buckets == [("0.001", 2), ("0.01", 4), ("+Inf", 5)]
    assert total == pytest.approx(0.5135)


class _LaggingSink(MemorySink):
    def backlog(self) -> tuple[int, int]:
        return 7, 3


def test_the_episode_log_backlog_is_a_gauge() -> None:
    core = GatewayCore(GatewayConfig(backend="null", robot_id=ROBOT), make_backend("null", clock="realtime"),
                       lambda eid, spec: _LaggingSink())  # fmt: skip
    core.start()
    try:
        with TestClient(create_app(core)) as c:
            assert value(scrape(c)[0], "dexmode_gateway_eplog_pending_records") == 0  # no episode yet
            core.create_episode(EpisodeSpec(task="idle", mode="teleop", max_steps=1_000_000))
            samples, _ = scrape(c)
            assert value(samples, "dexmode_gateway_eplog_pending_records") == 7
            assert value(samples, "dexmode_gateway_eplog_spilled_records") == 3
    finally:
        core.shutdown()


def test_a_redis_sink_reports_what_redis_does_not_have_yet(tmp_path, monkeypatch) -> None:
    from services.common.net import free_port
    from services.robot_gateway.eplog import RedisSink

    monkeypatch.setenv("DEXMODE_SPILL_DIR", str(tmp_path))
    sink = RedisSink(f"redis://127.0.0.1:{free_port()}/0", "ep-lag", EpisodeSpec(task="idle", mode="teleop"))
    try:
        for step in range(5):
            sink.event("pedal", step, {"left": True})
        pending, spilled = wait_until(lambda: (b := sink.backlog())[1] > 0 and b)  # type: ignore[misc]
        assert pending >= spilled > 0  # nobody answers on that port: the records wait on disk
    finally:
        sink.close()
