"""Health probes used by compose healthchecks and by the local launcher (no torch, no MuJoCo)."""

from __future__ import annotations

import time
import urllib.error
import urllib.request
from collections.abc import Callable


def grpc_serving(target: str, timeout: float = 2.0, service: str = "") -> bool:
    """True when ``grpc.health.v1`` at ``target`` answers SERVING."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from services.common.tls import load_tls, open_channel

    with open_channel(target, (), load_tls()) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
        except grpc.RpcError:
            return False
        return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


def wait_grpc_serving(
    target: str, timeout: float = 60.0, alive: Callable[[], bool] | None = None, describe: Callable[[], str] = str
) -> None:
    """Block until ``target`` reports SERVING; raise early when ``alive()`` turns False (the process died).

    Raises:
        RuntimeError: the process exited (``describe()`` says why, e.g. its log tail).
        TimeoutError: not SERVING within ``timeout``.
    """
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if alive is not None and not alive():
            raise RuntimeError(f"{target}: the server exited before SERVING\n{describe()}")
        if grpc_serving(target, timeout=1.0):
            return
        time.sleep(0.2)
    raise TimeoutError(f"{target} not SERVING within {timeout:.0f} s\n{describe()}")


def http_ok(url: str, timeout: float = 2.0) -> bool:
    """True when ``GET url`` answers 2xx."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:  # noqa: S310 (loopback probe)
            return 200 <= resp.status < 300
    except (urllib.error.URLError, OSError, ValueError):
        return False


def redis_ok(url: str, timeout: float = 2.0) -> bool:
    """True when Redis at ``url`` answers PING."""
    import redis

    try:
        return bool(redis.Redis.from_url(url, socket_timeout=timeout, socket_connect_timeout=timeout).ping())
    except (redis.RedisError, OSError):
        return False
