"""gRPC adapter: ``dexmode.v1.TeleopDeviceService.Connect``, the device protocol's second transport.

The fields are PROTOCOL.md's (``proto/dexmode/v1/teleop.proto``): each ``DeviceMessage`` is turned into the
protocol map the WebSocket carries and handed to the same core, and each reply map back into a ``DeviceReply``.
A refused station ends the call with ``FAILED_PRECONDITION``; a bad reading is answered with an ``error`` reply
and the stream goes on. The server runs on the HTTP app's event loop (started from its lifespan).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from typing import Any

import grpc

from services.common.errors import ConflictError, DecodeError, DexmodeError, UnavailableError
from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.proto_gen.dexmode.v1 import teleop_pb2, teleop_pb2_grpc
from services.teleop_gateway.config import TeleopConfig
from services.teleop_gateway.core import Session, TeleopCore
from services.teleop_gateway.readings import Hello, parse_message

SERVICE_NAME = "dexmode.v1.TeleopDeviceService"
log = logging.getLogger(__name__)


def message_to_map(msg: teleop_pb2.DeviceMessage) -> dict[str, Any]:
    """A ``DeviceMessage`` as the protocol's map (empty repeated fields are fields not sent)."""
    if msg.type == "hello":
        return {"type": "hello", "station": msg.station, "device": msg.device, "operator": msg.operator,
                "feedback": msg.feedback, "images": msg.images, "privileged": msg.privileged}  # fmt: skip
    out: dict[str, Any] = {"type": msg.type, "seq": int(msg.seq), "t": float(msg.t)}
    for group, left, right in (("arm", msg.arm_left, msg.arm_right), ("glove", msg.glove_left, msg.glove_right)):
        sides = {side: list(v) for side, v in (("left", left), ("right", right)) if len(v)}
        if sides:
            out[group] = sides
    if len(msg.head):
        out["head"] = list(msg.head)
    if len(msg.torso):
        out["torso"] = list(msg.torso)
    if msg.HasField("pedals"):
        p = msg.pedals
        out["pedals"] = {"left": p.left, "right": p.right, **({"skill": p.skill} if p.skill else {}),
                         **({"axis": p.axis} if p.axis else {})}  # fmt: skip
    return out


_REPEATED = ("hand_sources", "state", "torque", "wrench", "contacts", "vibro")
_SCALAR = ("station", "device", "operator", "calibration", "code", "error", "seq", "step", "t", "episode",
           "acked_seq", "link", "estop", "clamped")  # fmt: skip


def map_to_reply(msg: dict[str, Any]) -> teleop_pb2.DeviceReply:
    """A reply map (welcome, error, feedback) as a ``DeviceReply``."""
    reply = teleop_pb2.DeviceReply(type=msg["type"])
    for name in _SCALAR:
        if msg.get(name) is not None:
            setattr(reply, name, msg[name])
    for name in _REPEATED:
        if name in msg:
            getattr(reply, name).extend(msg[name])
    for cam, jpeg in (msg.get("images") or {}).items():
        reply.images[cam] = jpeg
    if msg.get("sim_state"):
        reply.sim_state = msg["sim_state"]
    return reply


class DeviceServicer(teleop_pb2_grpc.TeleopDeviceServiceServicer):
    """One device per ``Connect`` call, on the shared core."""

    def __init__(self, core: TeleopCore) -> None:
        self.core = core

    async def Connect(  # noqa: N802
        self, request_iterator: AsyncIterator[teleop_pb2.DeviceMessage], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[teleop_pb2.DeviceReply]:
        core = self.core
        requests = request_iterator.__aiter__()
        try:
            first = await requests.__anext__()
        except StopAsyncIteration:
            return
        try:
            hello = parse_message(message_to_map(first))
            if not isinstance(hello, Hello):
                raise DecodeError("type", "the first message must be a hello")
        except DexmodeError as exc:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, core.error(None, exc)["error"])
            return
        try:
            session = core.connect(hello)
        except ConflictError as exc:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION, core.error(None, exc, code=409)["error"])
            return
        except UnavailableError as exc:
            await context.abort(grpc.StatusCode.UNAVAILABLE, core.error(None, exc, code=503)["error"])
            return
        await core.wait_link()  # welcome says `link: up` once readings reach the robot
        reader = asyncio.ensure_future(self._read(requests, session))
        try:
            yield map_to_reply(core.welcome(session))
            while (item := await session.outbox.get()) is not None:
                kind, value = item
                yield map_to_reply(value if kind == "control" else core.render(session, value))
        finally:
            reader.cancel()
            core.disconnect(session)

    async def _read(self, requests: AsyncIterator[teleop_pb2.DeviceMessage], session: Session) -> None:
        try:
            async for msg in requests:
                try:
                    self.core.reading(session, message_to_map(msg))
                except DexmodeError as exc:
                    session.outbox.control(self.core.error(session, exc, int(msg.seq)))
        except (grpc.RpcError, asyncio.CancelledError):
            pass
        except Exception as exc:  # e.g. bytes that do not decode: the device's stream ends, the others go on
            log.warning("device %s: stream ended: %s", session.hello.device, " ".join(str(exc).split()))
        finally:
            self.core.disconnect(session)  # the device half-closed or went away: the stream ends


async def start_device_grpc(core: TeleopCore, cfg: TeleopConfig) -> GrpcServer:
    """Serve ``TeleopDeviceService`` (health, reflection, bearer auth when ``cfg.token``) on the running loop."""
    server = GrpcServer(ServerOptions(host=cfg.host, port=cfg.grpc_port, token=cfg.token, grace_s=1.0))
    teleop_pb2_grpc.add_TeleopDeviceServiceServicer_to_server(DeviceServicer(core), server.server)
    await server.start([SERVICE_NAME])
    await server.set_serving()
    return server
