"""``dexmode.v1.CopilotService`` over :class:`CopilotEngine` (grpc.aio): validate, convert, call the core.

Domain errors (bad shapes, NaN, unknown skill or axis) propagate to the shared interceptor, which answers
INVALID_ARGUMENT with the field named. Each ``Control`` call owns one :class:`HandStream`: the history lives as
long as the stream, and a new stream starts fresh.
"""

from __future__ import annotations

from collections.abc import AsyncIterator

import grpc

from services.common.proto_gen.dexmode.v1 import copilot_pb2, copilot_pb2_grpc
from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine


class CopilotServicer(copilot_pb2_grpc.CopilotServiceServicer):
    """Thin adapter: no logic beyond decoding requests and encoding replies."""

    def __init__(self, engine: CopilotEngine) -> None:
        self.engine = engine

    async def ListSkills(
        self, request: copilot_pb2.ListSkillsRequest, context: grpc.aio.ServicerContext
    ) -> copilot_pb2.ListSkillsResponse:
        skills = [
            copilot_pb2.SkillInfo(
                name=s.config.skill,
                axes=list(s.config.axes),
                control_hz=s.config.control_hz,
                checkpoint_id=s.config.checkpoint_id,
                history=s.config.obs.history,
                action_scale=s.config.action_scale,
            )
            for s in self.engine.skills.values()
        ]
        return copilot_pb2.ListSkillsResponse(skills=skills)

    async def Act(
        self, request: copilot_pb2.HandObservation, context: grpc.aio.ServicerContext
    ) -> copilot_pb2.HandCommand:
        return self.engine.act(HandObservation.from_proto(request)).to_proto()

    async def Control(
        self, request_iterator: AsyncIterator[copilot_pb2.HandObservation], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[copilot_pb2.HandCommand]:
        stream = self.engine.open_stream()
        try:
            async for request in request_iterator:
                yield self.engine.step(stream, HandObservation.from_proto(request)).to_proto()
        finally:
            self.engine.close_stream(stream)
