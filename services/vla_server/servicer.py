"""The gRPC adapter of :class:`VlaEngine`: convert, call, convert back (STYLE §7).

No logic lives here: domain errors raised on the way are mapped to status codes by the one
interceptor in :mod:`services.common.grpc_server`.
"""

from __future__ import annotations

import asyncio
import time

import grpc

from services.common import embodiment as emb
from services.common.codec import codec_pool, decode_image, decode_tensor, encode_tensor
from services.common.errors import ValidationError
from services.common.proto_gen.dexmode.v1 import tensor_pb2, vla_pb2, vla_pb2_grpc
from services.common.types import Observation
from services.vla_server.engine import VlaEngine
from services.vla_server.rtc import parse_prefix

DEFAULT_MAX_REQUEST_BYTES = 8 << 20
"""3 raw 224² frames are ~450 KiB; anything near this limit is a client bug, answered INVALID_ARGUMENT."""


class VlaServicer(vla_pb2_grpc.VlaServiceServicer):
    """``dexmode.v1.VlaService`` over one engine.

    JPEG frames are decoded on the codec pool, one frame per worker (PIL releases the GIL), so a message's
    frames and many robots' frames decode in parallel and the event loop that forms batches never stalls on
    them; raw frames are zero-copy views, decoded inline.
    """

    def __init__(self, engine: VlaEngine, max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES) -> None:
        self.engine = engine
        self.max_request_bytes = max_request_bytes

    def close(self) -> None:
        """Nothing to release: the codec pool is process-wide."""

    async def _observation(self, msg: vla_pb2.Observation) -> Observation:
        items = list(msg.images.items())
        if not any(img.encoding == tensor_pb2.Image.JPEG for _, img in items):
            return Observation.from_proto(msg)
        loop, pool = asyncio.get_running_loop(), codec_pool()
        frames = await asyncio.gather(
            *(loop.run_in_executor(pool, decode_image, img, f"observation.images[{k}]") for k, img in items)
        )
        return Observation.from_proto(msg, images=dict(zip((k for k, _ in items), frames, strict=True)))

    async def Infer(self, request: vla_pb2.InferRequest, context: grpc.aio.ServicerContext) -> vla_pb2.InferResponse:
        t0 = time.monotonic()
        size = request.ByteSize()
        if size > self.max_request_bytes:
            raise ValidationError("request", f"message of {size} bytes exceeds the limit of {self.max_request_bytes}")
        if not request.HasField("observation"):
            raise ValidationError("observation", "missing")
        obs = await self._observation(request.observation)
        remaining = context.time_remaining()
        deadline = None if remaining is None else t0 + remaining
        tail = (
            decode_tensor(request.previous_tail, "previous_tail", shape=(None, emb.ACTION_DIM), finite=True)
            if request.HasField("previous_tail")
            else None
        )
        result = await self.engine.submit(
            obs,
            seed=request.seed if request.has_seed else None,
            num_steps=request.num_steps,
            deadline=deadline,
            prefix=parse_prefix(tail, request.expected_delay_steps, self.engine.horizon),
        )
        t = result.timing
        return vla_pb2.InferResponse(
            actions=encode_tensor(result.chunk.actions),
            observation_step=result.chunk.step,
            checkpoint_id=result.chunk.checkpoint_id,
            timing=vla_pb2.ServerTiming(
                queue_ms=t.queue_ms,
                infer_ms=t.infer_ms,
                total_ms=1e3 * (time.monotonic() - t0),
                batch_size=t.batch_size,
            ),
            expert_counts=encode_tensor(result.chunk.expert_counts.astype("int64")),
        )

    async def GetMetadata(
        self, request: vla_pb2.GetMetadataRequest, context: grpc.aio.ServicerContext
    ) -> vla_pb2.GetMetadataResponse:
        return self.engine.metadata().to_proto()
