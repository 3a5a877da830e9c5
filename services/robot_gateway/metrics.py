"""Prometheus metrics, collected from the core at scrape time (no per-tick cost on the loop)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from services.robot_gateway.core import GatewayCore


class GatewayCollector(Collector):
    """Reads the active episode's counters and the e-stop state on every scrape."""

    def __init__(self, core: GatewayCore) -> None:
        self.core = core

    def collect(self) -> Iterator[GaugeMetricFamily | CounterMetricFamily]:
        robot = self.core.cfg.robot_id
        loop = self.core.latest()
        g = GaugeMetricFamily("dexmode_gateway_episode_active", "1 while an episode runs", labels=["robot"])
        g.add_metric([robot], 1.0 if loop is not None and loop.active else 0.0)
        yield g
        g = GaugeMetricFamily("dexmode_gateway_estop", "1 while the e-stop is engaged", labels=["robot"])
        g.add_metric([robot], 1.0 if self.core.estop_event.is_set() else 0.0)
        yield g
        if loop is None:
            return
        s = loop.stats.summary(loop.scheduler)
        c = CounterMetricFamily("dexmode_gateway_ticks", "ticks of the current (or last) episode", labels=["robot"])
        c.add_metric([robot], s["ticks"])
        yield c
        c = CounterMetricFamily("dexmode_gateway_overruns", "ticks that missed their deadline", labels=["robot"])
        c.add_metric([robot], s["overruns"])
        yield c
        for key in ("tick_ms_p50", "tick_ms_p99", "tick_rate_hz"):
            g = GaugeMetricFamily(f"dexmode_gateway_{key}", f"active episode {key}", labels=["robot"])
            g.add_metric([robot], float(s[key] or 0.0))
            yield g
        labels = ["robot", "side", "source"]
        c = CounterMetricFamily("dexmode_gateway_hand_source_ticks", "ticks per hand source", labels=labels)
        for side, counts in s["hand_sources"].items():
            for src, n in counts.items():
                c.add_metric([robot, side, src], n)
        yield c
        c = CounterMetricFamily("dexmode_gateway_events", "episode events by kind", labels=["robot", "kind"])
        for kind, n in s["events"].items():
            c.add_metric([robot, kind], n)
        yield c
        if "chunks" in s:
            ch = s["chunks"]
            c = CounterMetricFamily("dexmode_gateway_chunk_requests", "VLA chunk requests", labels=["robot", "outcome"])
            c.add_metric([robot, "ok"], ch["received"])
            c.add_metric([robot, "failed"], ch["failures"])
            yield c
            g = GaugeMetricFamily("dexmode_gateway_chunk_latency_ms_p50", "VLA round trip p50", labels=["robot"])
            g.add_metric([robot], float(ch["latency_ms_p50"] or 0.0))
            yield g


def render_metrics(core: GatewayCore) -> bytes:
    reg = CollectorRegistry()
    reg.register(GatewayCollector(core))
    return generate_latest(reg)
