"""Server plumbing shared by every DexMoDE gRPC server (DESIGN §1 rules, STYLE §8).

One place for: the ``grpc.aio`` server with ``grpc.health.v1`` and reflection, the mapping
of domain errors to status codes (one interceptor), optional bearer-token auth, request
metrics, message-size limits, a connection-age cap (so ``dns:///`` clients find new replicas),
INVALID_ARGUMENT for request bytes that do not parse, the ``x-request-id`` of each call in its
logs and trailing metadata, SIGTERM/SIGINT → NOT_SERVING → drain → ``stop(grace)``, the
Prometheus HTTP port and structured JSON logs.

    server = GrpcServer(ServerOptions(port=50051, token=os.environ.get("DEXMODE_VLA_TOKEN")))
    vla_pb2_grpc.add_VlaServiceServicer_to_server(servicer, server.server)
    await server.start(["dexmode.v1.VlaService"])
    await server.set_serving()            # only once the model is warm
    server.install_signal_handlers()
    await server.wait_for_termination()

Modules: ``interceptors`` (error mapping, metrics, auth, request ids), ``undecodable`` (requests
that do not parse), ``server`` (``ServerOptions``, ``GrpcServer``), ``json_logging``
(``JsonFormatter``, ``configure_json_logging``).
"""

from services.common.grpc_server.interceptors import (
    EXEMPT_FROM_AUTH,
    HEALTH_SERVICE,
    REFLECTION_SERVICE,
    RPC_ERRORS,
    RPC_IN_FLIGHT,
    RPC_LATENCY,
    RPC_REQUESTS,
    ErrorMappingInterceptor,
    TokenAuthInterceptor,
    status_for,
)
from services.common.grpc_server.json_logging import JsonFormatter, configure_json_logging
from services.common.grpc_server.server import GrpcServer, ServerOptions

__all__ = [
    "EXEMPT_FROM_AUTH",
    "HEALTH_SERVICE",
    "REFLECTION_SERVICE",
    "RPC_ERRORS",
    "RPC_IN_FLIGHT",
    "RPC_LATENCY",
    "RPC_REQUESTS",
    "ErrorMappingInterceptor",
    "GrpcServer",
    "JsonFormatter",
    "ServerOptions",
    "TokenAuthInterceptor",
    "configure_json_logging",
    "status_for",
]
