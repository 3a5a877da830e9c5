"""gRPC adapter: ``RobotGatewayService.Teleop`` (DESIGN §3), a thin layer over the core.

The server is the common plumbing (``services.common.grpc_server``: health, reflection, the domain-error
interceptor, optional bearer auth, graceful stop) on its own asyncio loop in a background thread, because
the gateway's main thread runs the REST app and the 50 Hz loop runs on a thread of its own. Commands from a
stream are decoded and merged into the core's teleop inbox (thread-safe) as they arrive; the response
stream sends one ``RobotFeedback`` per control tick (latest wins), waiting for ticks on a small thread pool
so the event loop never blocks. A robot has one operator stream at a time: a second one is refused with
FAILED_PRECONDITION, and when the open one ends, however it ends, the next tick holds.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import AsyncIterator, Coroutine
from typing import Any, TypeVar

import grpc

from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.proto_gen.dexmode.v1 import robot_pb2, robot_pb2_grpc
from services.common.teleop import TeleopCommand
from services.robot_gateway.core import GatewayCore

SERVICE_NAME = "dexmode.v1.RobotGatewayService"
T = TypeVar("T")


class TeleopServicer(robot_pb2_grpc.RobotGatewayServiceServicer):
    """Operator stream in, robot feedback out; a bad command ends the stream with INVALID_ARGUMENT, a second
    concurrent stream is FAILED_PRECONDITION (the core's ConflictError).

    Args:
        core: the gateway core whose teleop inbox and feedback hub the stream uses.
        pool: threads that wait on the feedback hub and JPEG-encode frames (one busy per open stream).
        feedback_timeout_s: how long one wait for a newer tick lasts before the stream checks its reader again.
    """

    def __init__(self, core: GatewayCore, pool: concurrent.futures.Executor, feedback_timeout_s: float = 0.5) -> None:
        self.core, self.pool, self.timeout = core, pool, feedback_timeout_s

    async def _read(self, requests: AsyncIterator[robot_pb2.TeleopCommand]) -> None:
        """Merge every command of the stream into the inbox; a DecodeError ends the stream (raised to the caller)."""
        try:
            async for msg in requests:
                cmd = TeleopCommand.from_proto(msg)
                t = cmd.targets
                self.core.teleop_command(cmd.seq, t.arm, t.hand, t.body, cmd.pedals)
        except grpc.RpcError:
            pass  # the operator went away: the stream just ends

    def _next(self, version: int, sent_frames: object) -> tuple[int, robot_pb2.RobotFeedback | None, object]:
        """On the pool: wait for a tick newer than ``version`` and encode it; frames only when they are new."""
        version, fb = self.core.feedback.wait_newer(version, self.timeout)
        if fb is None:
            return version, None, sent_frames
        new_frames = bool(fb.images) and fb.images is not sent_frames  # a new camera frame: JPEG it once
        return version, fb.to_proto(with_images=new_frames), fb.images if new_frames else sent_frames

    async def Teleop(  # noqa: N802
        self, request_iterator: AsyncIterator[robot_pb2.TeleopCommand], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[robot_pb2.RobotFeedback]:
        loop = asyncio.get_running_loop()
        self.core.open_operator_stream()  # ConflictError -> FAILED_PRECONDITION: one operator station per robot
        reader = asyncio.ensure_future(self._read(request_iterator))
        version, sent_frames = 0, None
        try:
            while not reader.done():
                tick = loop.run_in_executor(self.pool, self._next, version, sent_frames)
                await asyncio.wait((reader, tick), return_when=asyncio.FIRST_COMPLETED)
                if reader.done():
                    break
                version, msg, sent_frames = await tick
                if msg is not None:
                    yield msg
            reader.result()  # a DecodeError becomes INVALID_ARGUMENT in the common error interceptor
        finally:  # half-closed, refused, cancelled or the client died: hold at once, free the robot for the next
            reader.cancel()
            self.core.close_operator_stream()


class TeleopServer:
    """The Teleop gRPC server on the common plumbing, on its own event loop thread.

    Health is SERVING once :meth:`start` returns; :meth:`set_serving` flips it (shutdown turns it NOT_SERVING
    first) and :meth:`stop` drains open streams for up to the grace period, then stops.

    Args:
        core: the gateway core the servicer adapts.
        options: where to listen, the optional bearer token, the grace period.
        workers: threads for waiting on ticks (one per open stream).
    """

    def __init__(self, core: GatewayCore, options: ServerOptions, workers: int = 8) -> None:
        self.core, self.options = core, options
        self.grpc: GrpcServer | None = None  # built on the loop thread: grpc.aio binds to the running loop
        self.port = 0
        self._pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="teleop")
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="teleop-grpc-loop", daemon=True)

    def _call(self, coro: Coroutine[Any, Any, T], timeout: float | None = 30.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _start(self) -> int:
        self.grpc = GrpcServer(self.options)
        robot_pb2_grpc.add_RobotGatewayServiceServicer_to_server(
            TeleopServicer(self.core, self._pool), self.grpc.server
        )
        port = await self.grpc.start([SERVICE_NAME])
        await self.grpc.set_serving()
        return port

    def start(self, timeout: float = 30.0) -> int:
        """Bind, start and turn SERVING; returns the bound port."""
        self._thread.start()
        try:
            self.port = self._call(self._start(), timeout)
        except BaseException:
            self.stop(0)
            raise
        return self.port

    def set_serving(self, serving: bool = True) -> None:
        if self.grpc is not None:
            self._call(self.grpc.set_serving(serving))

    def stop(self, grace_s: float | None = None) -> None:
        """NOT_SERVING -> wait for open streams (up to the grace) -> stop; then end the loop thread (idempotent)."""
        if self._loop.is_running():
            grace = self.options.grace_s if grace_s is None else grace_s
            if self.grpc is not None:
                self._call(self.grpc.shutdown(grace), timeout=grace + 5.0)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
        self._pool.shutdown(wait=False, cancel_futures=True)


def start_grpc(
    core: GatewayCore, port: int, host: str = "0.0.0.0", token: str | None = None, grace_s: float = 5.0
) -> TeleopServer:
    """Serve Teleop with grpc.health.v1 and reflection on ``host:port`` (0 = a free port, see ``.port``).

    ``token`` None serves without auth; a token makes every Teleop call need ``authorization: Bearer <token>``.
    """
    server = TeleopServer(core, ServerOptions(host=host, port=port, token=token, grace_s=grace_s))
    server.start()
    return server
