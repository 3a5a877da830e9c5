"""The gateway's only door to the servers: adapters over ``services.common.clients`` (no torch).

Request ids: the scheduler binds one per chunk request and the copilot link one per Control stream
(``services.common.net.request_id_scope``); the clients send the bound id as ``x-request-id``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Any

from services.common.types import ActionChunk, HandCommand, HandObservation, Observation
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.copilot_link import StreamFn
from services.robot_gateway.scheduler import InferFn

log = logging.getLogger(__name__)
MakeInfer = Callable[[EpisodeSpec], InferFn]
"""Per episode, the VLA chunk source (seeded and configured from the episode)."""


def vla_infer_factory(cfg: GatewayConfig) -> tuple[MakeInfer, Callable[[], None]]:
    """One VLA channel for the gateway; per episode, an infer function seeded by (episode seed, step).

    No client-side retries: a failed request is reported at once so the loop holds, and the
    scheduler retries with its own back-off.
    """
    from services.common.clients.vla import RetryPolicy, VlaClient

    client = VlaClient(cfg.vla_target, timeout=cfg.vla_deadline_s, retry=RetryPolicy(attempts=1), robot_id=cfg.robot_id)

    def make(spec: EpisodeSpec) -> InferFn:
        def infer(obs: Observation, **rtc: Any) -> ActionChunk:
            seed = (spec.seed * 1_000_003 + obs.step) % (1 << 63)
            return client.infer(obs, seed=seed, num_steps=spec.num_steps, **rtc)

        return infer

    return make, client.close


def copilot_opener(cfg: GatewayConfig) -> tuple[Callable[[str, str, str], StreamFn], float | None, Callable[[], None]]:
    """A Control-stream opener per (side, skill, axis), the server's control rate if reachable, and a closer."""
    from services.common.clients.copilot import CopilotClient

    client = CopilotClient(cfg.copilot_target, timeout=1.0)
    hz: float | None = None
    try:
        rates = [s.control_hz for s in client.list_skills() if s.control_hz > 0]
        hz = max(rates) if rates else None
    except Exception as exc:  # not up yet: use the configured rate; streams retry on their own
        log.warning("copilot %s not reachable at start (%s); using %.1f Hz", cfg.copilot_target, exc, cfg.copilot_hz)

    def opener(side: str, skill: str, axis: str) -> StreamFn:
        def stream(requests: Iterator[HandObservation]) -> Iterator[HandCommand]:
            with client.control() as hand:
                for obs in requests:
                    yield hand.step(obs)

        return stream

    return opener, hz, client.close
