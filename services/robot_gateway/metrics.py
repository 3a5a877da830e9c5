"""Prometheus metrics, collected from the core at scrape time (no per-tick cost on the loop beyond its counters).

Conventions (Prometheus'): base units (seconds), ``_total`` counters that only grow while the gateway runs
(:class:`~services.robot_gateway.stats.GatewayTotals`, across episodes), histograms rather than percentiles, and a
``robot`` label on every series. An episode's own percentiles stay in its summary (``GET /v1/episodes/{id}``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from services.robot_gateway.stats import Histogram

if TYPE_CHECKING:
    from services.robot_gateway.core import GatewayCore

PREFIX = "dexmode_gateway_"


class GatewayCollector(Collector):
    """Reads the gateway's totals, the e-stop and the newest episode's log backlog on every scrape."""

    def __init__(self, core: GatewayCore) -> None:
        self.core = core

    def collect(self) -> Iterator[Metric]:
        robot, t = self.core.cfg.robot_id, self.core.totals
        loop = self.core.latest()
        yield _gauge("episode_active", "1 while an episode runs", robot, float(loop is not None and loop.active))
        yield _gauge("estop", "1 while the e-stop is engaged", robot, float(self.core.estop_event.is_set()))
        yield _counter("ticks", "control ticks run", robot, t.ticks)
        yield _counter("overruns", "ticks that missed their deadline", robot, t.overruns)
        yield _counter("copilot_ticks", "ticks in which a copilot commanded a hand", robot, t.copilot_ticks)
        yield _counter("hand_source_ticks", "ticks per hand and who commanded it", robot,
                       {(side, src): n for (side, src), n in t.hand_sources.items()}, ("side", "source"))  # fmt: skip
        yield _counter("events", "episode events by kind", robot, {(k,): n for k, n in t.events.items()}, ("kind",))
        yield _counter("episodes", "finished episodes by final status", robot,
                       {(k,): n for k, n in t.episodes.items()}, ("status",))  # fmt: skip
        yield _counter("chunk_requests", "VLA chunk requests by outcome", robot,
                       {(k,): t.chunks[k] for k in ("ok", "failed")}, ("outcome",))  # fmt: skip
        yield _histogram("tick_seconds", "work of one control tick (the pacing sleep excluded)", robot, t.tick_seconds)
        yield _histogram("chunk_latency_seconds", "VLA chunk round trip, request to answer", robot, t.chunk_seconds)
        pending, spilled = _log_backlog(loop.deps.sink) if loop is not None else (0, 0)
        yield _gauge("eplog_pending_records", "records of the newest episode not yet in Redis", robot, pending)
        yield _gauge("eplog_spilled_records", "of those, records waiting in the spill file", robot, spilled)


def _gauge(name: str, doc: str, robot: str, value: float) -> GaugeMetricFamily:
    g = GaugeMetricFamily(PREFIX + name, doc, labels=["robot"])
    g.add_metric([robot], float(value))
    return g


def _counter(
    name: str, doc: str, robot: str, value: int | dict[tuple[str, ...], int], labels: tuple[str, ...] = ()
) -> CounterMetricFamily:
    """``name`` + ``_total``; ``value`` is one number, or one per label values (after ``robot``)."""
    c = CounterMetricFamily(PREFIX + name, doc, labels=["robot", *labels])
    for key, n in value.items() if isinstance(value, dict) else [((), value)]:
        c.add_metric([robot, *key], float(n))
    return c


def _histogram(name: str, doc: str, robot: str, hist: Histogram) -> HistogramMetricFamily:
    h = HistogramMetricFamily(PREFIX + name, doc, labels=["robot"])
    buckets, total = hist.cumulative()
    h.add_metric([robot], [(le, float(n)) for le, n in buckets], sum_value=total)
    return h


def _log_backlog(sink: Any) -> tuple[int, int]:
    """(pending, spilled) records of the episode-log sinks that write to Redis (memory sinks have none)."""
    pending = spilled = 0
    for s in getattr(sink, "sinks", (sink,)):  # a TeeSink's parts
        backlog = getattr(s, "backlog", None)
        if backlog is not None:
            p, sp = backlog()
            pending, spilled = pending + p, spilled + sp
    return pending, spilled


def render_metrics(core: GatewayCore) -> bytes:
    reg = CollectorRegistry()
    reg.register(GatewayCollector(core))
    return generate_latest(reg)
