"""gRPC adapter: ``RobotGatewayService.Teleop`` (DESIGN §3), a thin layer over the core.

Commands from the stream are decoded and merged into the core's teleop inbox on a reader
thread; the response stream sends one ``RobotFeedback`` per control tick (latest wins).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent import futures

import grpc
import numpy as np

from services.common import embodiment as emb
from services.common.codec import decode_tensor, encode_image, encode_tensor
from services.common.errors import DecodeError
from services.common.proto_gen.dexmode.v1 import robot_pb2, robot_pb2_grpc
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.teleop import Feedback, Pedals

_GROUPS = (("arm", 2 * emb.ARM_DOF), ("hand", 2 * emb.HAND_DOF), ("body", len(emb.BODY_JOINTS)))


def decode_teleop(msg: robot_pb2.TeleopCommand) -> tuple[dict[str, np.ndarray | None], Pedals | None]:
    """Decode the groups that are set (shape and finiteness checked) and the pedals."""
    groups: dict[str, np.ndarray | None] = {}
    for name, dim in _GROUPS:
        if not msg.HasField(name):  # type: ignore[arg-type]
            groups[name] = None
            continue
        groups[name] = decode_tensor(getattr(msg, name), name, shape=(dim,), finite=True).astype(np.float32)
    pedals = None
    if msg.HasField("pedals"):
        p = msg.pedals
        if p.skill and p.skill not in ("hold", "rotate"):
            raise DecodeError("pedals.skill", f"expected 'hold' or 'rotate', got {p.skill!r}")
        pedals = Pedals(p.left_copilot, p.right_copilot, p.skill or "hold", p.axis or "z+")
    return groups, pedals


def encode_feedback(fb: Feedback, images: dict | None = None) -> robot_pb2.RobotFeedback:
    """One feedback message; ``images`` are already-encoded JPEG ``Image`` messages (low rate)."""
    return robot_pb2.RobotFeedback(
        images=images or {},
        step=fb.step, timestamp=fb.timestamp, state=encode_tensor(fb.state), force=encode_tensor(fb.force),
        tactile=encode_tensor(fb.tactile), contacts=fb.contacts(), hand_sources=list(fb.hand_sources),
        acked_seq=fb.acked_seq, estop=fb.estop,
    )  # fmt: skip


class TeleopServicer(robot_pb2_grpc.RobotGatewayServiceServicer):
    """Operator stream in, robot feedback out."""

    def __init__(self, core: GatewayCore, feedback_timeout_s: float = 0.5) -> None:
        self.core, self.timeout = core, feedback_timeout_s

    def Teleop(self, request_iterator: Iterator[robot_pb2.TeleopCommand], context: grpc.ServicerContext):  # noqa: N802
        done = threading.Event()
        error: list[str] = []

        def read() -> None:
            try:
                for msg in request_iterator:
                    groups, pedals = decode_teleop(msg)
                    self.core.teleop_command(int(msg.seq), groups["arm"], groups["hand"], groups["body"], pedals)
            except DecodeError as exc:
                error.append(str(exc))
            except grpc.RpcError:
                pass
            finally:
                done.set()

        threading.Thread(target=read, name="teleop-reader", daemon=True).start()
        version, sent_frames = 0, None
        while context.is_active() and not done.is_set():
            version, fb = self.core.feedback.wait_newer(version, self.timeout)
            if fb is None or done.is_set():
                continue
            images = None
            if fb.images and fb.images is not sent_frames:  # a new camera frame (10 Hz): JPEG it once
                sent_frames = fb.images
                images = {k: encode_image(v, "jpeg", quality=75) for k, v in fb.images.items()}
            yield encode_feedback(fb, images)
        if error:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, error[0])


def start_grpc(core: GatewayCore, port: int, host: str = "0.0.0.0", workers: int = 8) -> tuple[grpc.Server, int]:
    """Serve Teleop with grpc.health.v1 and reflection; returns (server, bound port)."""
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grpc"))
    robot_pb2_grpc.add_RobotGatewayServiceServicer_to_server(TeleopServicer(core), server)
    hs = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    names = (robot_pb2.DESCRIPTOR.services_by_name["RobotGatewayService"].full_name, reflection.SERVICE_NAME)
    reflection.enable_server_reflection((*names, health.SERVICE_NAME), server)
    bound = server.add_insecure_port(f"{host}:{port}")
    server.start()
    for name in ("", names[0]):
        hs.set(name, health_pb2.HealthCheckResponse.SERVING)
    server.health = hs  # type: ignore[attr-defined]
    return server, bound
