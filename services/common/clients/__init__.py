"""Typed gRPC clients for every DexMoDE service; torch-free, so gateway images stay small (DESIGN §1)."""

from services.common.clients.robot import RobotGatewayClient
from services.common.clients.teleop_stream import TeleopStream
from services.common.clients.vla import AsyncVlaClient, RetryPolicy, VlaClient, VlaMetadata, synthetic_observation

__all__ = [
    "AsyncVlaClient",
    "RetryPolicy",
    "RobotGatewayClient",
    "TeleopStream",
    "VlaClient",
    "VlaMetadata",
    "synthetic_observation",
]
