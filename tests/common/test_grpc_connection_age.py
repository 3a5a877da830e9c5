"""Servers cap connection age, so ``dns:///`` round-robin clients find replicas added after they resolved.

The name resolves through a DNS server of the test's own (gRPC's ``dns://DNS_HOST:PORT/name:port`` target), so
its answer can grow from one replica to two while the client runs, exactly as ``docker compose up --scale`` or
an autoscaler makes it grow. The replicas listen on 127.0.0.1 and 127.0.0.2, on the same port.
"""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Iterator

import grpc
import pytest

from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.net import balanced_channel_options, free_port

NAME = "replicas.dexmode.test"
A, AAAA = 1, 28

pytestmark = pytest.mark.skipif(
    os.environ.get("GRPC_DNS_RESOLVER", "ares") != "ares", reason="a DNS server authority needs the c-ares resolver"
)


class StubDns:
    """A UDP DNS server on loopback that answers A queries for any name with :attr:`addresses` (TTL 0)."""

    def __init__(self, addresses: list[str]) -> None:
        self.addresses = addresses
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="stub-dns", daemon=True)
        self._thread.start()

    def _answer(self, query: bytes) -> bytes:
        qid = struct.unpack(">H", query[:2])[0]
        end = 12
        while query[end]:  # the question's name: length-prefixed labels, then a zero byte
            end += query[end] + 1
        qtype = struct.unpack(">H", query[end + 1 : end + 3])[0]
        answers = self.addresses if qtype == A else []  # AAAA and the rest: no records
        reply = struct.pack(">HHHHHH", qid, 0x8180, 1, len(answers), 0, 0) + query[12 : end + 5]
        for address in answers:  # 0xC00C points back at the question's name
            reply += struct.pack(">HHHIH", 0xC00C, A, 1, 0, 4) + socket.inet_aton(address)
        return reply

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                query, peer = self.sock.recvfrom(512)
            except TimeoutError:
                continue
            self.sock.sendto(self._answer(query), peer)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


@pytest.fixture
def dns() -> Iterator[StubDns]:
    server = StubDns(["127.0.0.1"])
    yield server
    server.close()


def _counting_handler(calls: Counter[str], name: str) -> grpc.GenericRpcHandler:
    async def unary(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        calls[name] += 1
        return name.encode()

    async def echo(requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext) -> AsyncIterator[bytes]:
        async for request in requests:
            yield request

    return grpc.method_handlers_generic_handler(
        "test.Replica",
        {
            "Call": grpc.unary_unary_rpc_method_handler(unary),  # type: ignore[arg-type]
            "Echo": grpc.stream_stream_rpc_method_handler(echo),  # type: ignore[arg-type]
        },
    )


async def _replica(host: str, port: int, calls: Counter[str], **options: float | None) -> GrpcServer:
    server = GrpcServer(ServerOptions(host=host, port=port, grace_s=0.2, **options))  # type: ignore[arg-type]
    server.server.add_generic_rpc_handlers((_counting_handler(calls, host),))
    await server.start(["test.Replica"])
    return server


def _channel(dns: StubDns, port: int) -> grpc.aio.Channel:
    """The clients' balanced options, re-resolving at most every 100 ms (the default waits 30 s)."""
    options = [*balanced_channel_options(), ("grpc.dns_min_time_between_resolutions_ms", 100)]
    return grpc.aio.insecure_channel(f"dns://127.0.0.1:{dns.port}/{NAME}:{port}", options=options)


def test_server_options_turn_into_connection_age_args() -> None:
    args = dict(ServerOptions().channel_args())
    assert args["grpc.max_connection_age_ms"] == 30_000 and "grpc.max_connection_age_grace_ms" not in args
    args = dict(ServerOptions(max_connection_age_s=2.5, max_connection_age_grace_s=5.0).channel_args())
    assert args["grpc.max_connection_age_ms"] == 2_500 and args["grpc.max_connection_age_grace_ms"] == 5_000
    assert "grpc.max_connection_age_ms" not in dict(ServerOptions(max_connection_age_s=None).channel_args())


@pytest.mark.parametrize(("age_s", "finds_it"), [(1.0, True), (None, False)], ids=["capped", "uncapped"])
def test_a_replica_added_later_gets_calls_once_connections_age(
    dns: StubDns, age_s: float | None, finds_it: bool
) -> None:
    """Capped: within about the age the new replica takes calls. Uncapped: it never does (the old behaviour)."""

    async def main() -> tuple[Counter[str], float]:
        port, calls = free_port(), Counter[str]()
        replicas = [await _replica("127.0.0.1", port, calls, max_connection_age_s=age_s)]
        try:
            async with _channel(dns, port) as channel:
                call = channel.unary_unary("/test.Replica/Call")
                for _ in range(5):
                    await call(b"", timeout=5, wait_for_ready=True)
                assert calls == {"127.0.0.1": 5}
                replicas.append(await _replica("127.0.0.2", port, calls, max_connection_age_s=age_s))
                dns.addresses = ["127.0.0.1", "127.0.0.2"]  # the replica is up and resolvable: scale-out is done
                t0 = time.monotonic()
                while time.monotonic() - t0 < (4.0 if finds_it else 2.5) and calls["127.0.0.2"] < 5:
                    await call(b"", timeout=5, wait_for_ready=True)
                    await asyncio.sleep(0.01)
                waited = time.monotonic() - t0
        finally:
            for server in replicas:
                await server.shutdown(0)
        return calls, waited

    calls, waited = asyncio.run(main())
    if finds_it:
        assert calls["127.0.0.2"] >= 5, (calls, waited)
        assert waited < 3.0, waited  # age 1 s ± 10 %, then a reconnect and a re-resolution
    else:
        assert calls["127.0.0.2"] == 0, calls


def test_an_open_stream_outlives_the_age_unless_a_grace_is_set() -> None:
    """Grace None (the default) lets a stream on an aged connection go on; a grace ends it after age + grace."""

    async def main() -> dict[str, str]:
        calls = Counter[str]()
        servers = {
            "default": await _replica("127.0.0.1", 0, calls, max_connection_age_s=0.5),
            "grace": await _replica("127.0.0.1", 0, calls, max_connection_age_s=0.5, max_connection_age_grace_s=0.3),
        }
        outcome: dict[str, str] = {}
        try:
            for name, server in servers.items():
                async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                    stream = channel.stream_stream("/test.Replica/Echo")()
                    try:
                        for i in range(25):  # 2.5 s: five times the age
                            await stream.write(b"%d" % i)
                            assert await stream.read() == b"%d" % i
                            await asyncio.sleep(0.1)
                        outcome[name] = "open"
                    except (grpc.aio.AioRpcError, asyncio.InvalidStateError):  # cut: a read fails, or a late write
                        outcome[name] = (await stream.code()).name
                    stream.cancel()
        finally:
            for server in servers.values():
                await server.shutdown(0)
        return outcome

    outcome = asyncio.run(main())
    assert outcome["default"] == "open"
    assert outcome["grace"] == "UNAVAILABLE", outcome
