"""The torch-free client: targets, round-robin across replicas, retry on UNAVAILABLE, the async twin."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest

from services.common.clients.vla import AsyncVlaClient, RetryPolicy, VlaClient, normalize_target
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import VlaEngine
from services.vla_server.server import ServerThread, VlaServer, VlaServerConfig
from tests.vla_server.conftest import make_engine, make_server


def test_normalize_target() -> None:
    assert normalize_target("vla:50051") == "dns:///vla:50051"
    assert normalize_target("dns:///vla:50051") == "dns:///vla:50051"
    assert normalize_target("ipv4:127.0.0.1:1,127.0.0.1:2") == "ipv4:127.0.0.1:1,127.0.0.1:2"


def test_client_package_imports_no_torch() -> None:
    code = "import sys, services.common.clients; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_dns_target(server: ServerThread) -> None:
    with VlaClient(f"dns:///localhost:{server.port}", token="") as c:
        assert c.infer(synthetic_observation(0), seed=0).actions.shape == (50, 64)


def test_round_robin_spreads_calls_over_replicas() -> None:
    engines = [make_engine(), make_engine()]
    servers = [make_server(e) for e in engines]
    try:
        target = "ipv4:" + ",".join(f"127.0.0.1:{s.port}" for s in servers)
        with VlaClient(target, token="") as c:
            c.wait_ready()
            chunks = [c.infer(synthetic_observation(0), seed=5) for _ in range(8)]
        assert all(e.model_calls >= 2 for e in engines), [e.model_calls for e in engines]
        # Replicas of one preset and seed hold the same weights, so any replica gives the same chunk.
        assert all(np.array_equal(ch.actions, chunks[0].actions) for ch in chunks)
    finally:
        for s in servers:
            s.stop()


def test_retries_unavailable_until_the_model_is_loaded() -> None:
    gate = threading.Event()
    engine = make_engine()

    def loader() -> VlaEngine:
        gate.wait(10)
        return engine

    srv = ServerThread(VlaServer(VlaServerConfig(host="127.0.0.1", port=0), loader=loader)).start(wait=False)
    try:
        while srv.port == 0:
            time.sleep(0.01)
        threading.Timer(0.3, gate.set).start()
        retry = RetryPolicy(attempts=50, initial_backoff_s=0.02, max_backoff_s=0.1)
        with VlaClient(f"127.0.0.1:{srv.port}", timeout=10, token="", retry=retry) as c:
            t0 = time.monotonic()
            assert c.infer(synthetic_observation(0)).actions.shape == (50, 64)
            assert time.monotonic() - t0 >= 0.25  # it really waited through UNAVAILABLE answers
        with VlaClient(f"127.0.0.1:{srv.port}", timeout=2, token="", retry=RetryPolicy(attempts=1)) as c:
            assert c.metadata().horizon == 50
    finally:
        gate.set()
        srv.stop()


def test_no_retry_gives_up_at_once_on_a_dead_target() -> None:
    with VlaClient("127.0.0.1:1", timeout=5, token="", retry=RetryPolicy(attempts=1)) as c:
        t0 = time.monotonic()
        with pytest.raises(grpc.RpcError) as info:
            c.infer(synthetic_observation(0))
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        assert time.monotonic() - t0 < 4


def test_async_client(server: ServerThread, engine: VlaEngine) -> None:
    async def main() -> list[np.ndarray]:
        async with AsyncVlaClient(f"127.0.0.1:{server.port}", token="", image_encoding="jpeg") as c:
            assert (await c.metadata()).horizon == 50
            chunks = await asyncio.gather(*[c.infer(synthetic_observation(i), seed=i) for i in range(4)])
            return [ch.actions for ch in chunks]

    out = asyncio.run(main())
    assert [a.shape for a in out] == [(50, 64)] * 4
