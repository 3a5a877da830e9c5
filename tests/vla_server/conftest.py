"""Real VLA servers on loopback with the ``tiny`` preset: an engine, a server thread, clients, observations."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import grpc
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common.clients.vla import VlaClient
from services.common.types import Observation
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import EngineConfig, VlaEngine
from services.vla_server.server import ServerThread, VlaServer, VlaServerConfig

torch.set_num_threads(1)

SMALL_REQUEST_LIMIT = 1 << 20  # 1 MiB: a normal request is ~450 KiB, so oversized messages are cheap to build


def make_engine(**config: object) -> VlaEngine:
    return VlaEngine.load("tiny", config=EngineConfig(**config))  # type: ignore[arg-type]


def make_server(engine: VlaEngine, **config: object) -> ServerThread:
    """A started server on a free loopback port (gRPC; openpi too when ``openpi_port`` is given)."""
    cfg = VlaServerConfig(host="127.0.0.1", port=0, max_request_bytes=SMALL_REQUEST_LIMIT, grace_s=5.0, **config)  # type: ignore[arg-type]
    return ServerThread(VlaServer(cfg, engine)).start()


def health_status(port: int, service: str = "dexmode.v1.VlaService") -> str:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=2)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


@pytest.fixture(scope="module")
def engine() -> VlaEngine:
    """Batching on: up to 8 requests, 20 ms window (wide enough that concurrent tests batch reliably)."""
    return make_engine(max_batch=8, max_queue_delay_ms=20.0)


@pytest.fixture(scope="module")
def server(engine: VlaEngine) -> Iterator[ServerThread]:
    srv = make_server(engine, openpi_port=0)
    yield srv
    srv.stop()


@pytest.fixture()
def client(server: ServerThread) -> Iterator[VlaClient]:
    with VlaClient(f"127.0.0.1:{server.port}", timeout=10.0, token="") as c:
        yield c


@pytest.fixture()
def make_obs() -> Callable[..., Observation]:
    return synthetic_observation
