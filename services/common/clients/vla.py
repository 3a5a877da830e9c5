"""Typed client for ``dexmode.v1.VlaService``; needs no torch.

    with VlaClient("dns:///vla_server:50051", timeout=1.0) as vla:
        chunk = vla.infer(observation, seed=7)      # ActionChunk, actions [50, 64] float32

``dns:///host:port`` resolves every replica behind one name and spreads calls round-robin (the servers
cap connection age, so replicas added later are found on a reconnect); a call answered UNAVAILABLE is
retried with exponential backoff inside its deadline. Other failures surface as ``grpc.RpcError`` with
the server's status code and message. Every call carries ``x-request-id`` metadata: the id bound with
``services.common.net.request_id_scope``, else a fresh one (the same id for its retries).

``VlaMetadata`` and ``synthetic_observation`` live in ``services.common.vla_values`` (the server uses
them too) and are re-exported here.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from services.common.codec import encode_tensor
from services.common.net import balanced_channel_options, request_id_metadata
from services.common.proto_gen.dexmode.v1 import vla_pb2, vla_pb2_grpc
from services.common.tls import load_tls, open_channel
from services.common.types import ActionChunk, Observation
from services.common.vla_values import VlaMetadata, synthetic_observation

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "SERVICE",
    "TOKEN_ENV",
    "AsyncVlaClient",
    "RetryPolicy",
    "VlaClient",
    "VlaMetadata",
    "channel_options",
    "make_request",
    "normalize_target",
    "synthetic_observation",
]

TOKEN_ENV = "DEXMODE_VLA_TOKEN"
"""Environment variable holding the bearer token, read by both the server and (by default) the client."""
SERVICE = "dexmode.v1.VlaService"
DEFAULT_MAX_MESSAGE_BYTES = 64 << 20


def normalize_target(target: str) -> str:
    """``host:port`` → ``dns:///host:port``; targets that already name a resolver are kept."""
    return target if "://" in target or target.startswith(("unix:", "ipv4:", "ipv6:", "dns:")) else f"dns:///{target}"


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, Any]]:
    """Channel options: round-robin across every resolved address, message limits, keepalive."""
    return balanced_channel_options(max_message_bytes)


@dataclass(frozen=True)
class RetryPolicy:
    """Retry UNAVAILABLE up to ``attempts`` times with jittered exponential backoff, within the call's deadline."""

    attempts: int = 4
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 1.0
    multiplier: float = 2.0
    retry_codes: tuple[grpc.StatusCode, ...] = (grpc.StatusCode.UNAVAILABLE,)

    def backoff(self, attempt: int) -> float:
        """Seconds to wait before retry number ``attempt`` (1-based), with full jitter."""
        return random.uniform(0, min(self.max_backoff_s, self.initial_backoff_s * self.multiplier ** (attempt - 1)))


def make_request(
    obs: Observation,
    *,
    seed: int | None,
    num_steps: int,
    image_encoding: str,
    robot_id: str,
    previous_tail: np.ndarray | None = None,
    expected_delay_steps: int = 0,
) -> vla_pb2.InferRequest:
    """The ``InferRequest`` for one observation (``seed=None``: the server picks the noise).

    Real-time chunking: ``previous_tail`` ``[k, 64]`` is what the robot still has of the previous chunk from
    ``obs.step`` on, and ``expected_delay_steps`` how many of those ticks pass before the answer arrives; the
    new chunk then equals the tail over the delay and blends into it after.
    """
    req = vla_pb2.InferRequest(
        seed=seed or 0,
        has_seed=seed is not None,
        num_steps=num_steps,
        robot_id=robot_id,
        expected_delay_steps=expected_delay_steps,
    )
    obs.fill_proto(req.observation, image_encoding)  # in place: a constructor argument would be copied whole
    if previous_tail is not None:
        req.previous_tail.CopyFrom(encode_tensor(np.asarray(previous_tail, dtype=np.float32)))
    return req


class _Base:
    """What the blocking and the asyncio client share; each supplies its channel factory."""

    _aio: bool = False

    def __init__(
        self,
        target: str,
        *,
        timeout: float = 2.0,
        token: str | None = None,
        retry: RetryPolicy | None = None,
        image_encoding: str = "raw",
        robot_id: str = "",
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.target = normalize_target(target)
        self.timeout = timeout
        self.retry = retry or RetryPolicy()
        self.image_encoding = image_encoding
        self.robot_id = robot_id
        token = os.environ.get(TOKEN_ENV) if token is None else token
        self._metadata: Sequence[tuple[str, str]] = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = open_channel(self.target, channel_options(max_message_bytes), load_tls(), aio=self._aio)
        self._stub = vla_pb2_grpc.VlaServiceStub(self._channel)

    def _request(
        self, obs: Observation, seed: int | None, num_steps: int, tail: Any = None, delay: int = 0
    ) -> vla_pb2.InferRequest:
        return make_request(
            obs,
            seed=seed,
            num_steps=num_steps,
            image_encoding=self.image_encoding,
            robot_id=self.robot_id,
            previous_tail=tail,
            expected_delay_steps=delay,
        )

    def _call_metadata(self) -> tuple[tuple[str, str], ...]:
        """The auth token and the call's request id (the bound one, else a fresh one)."""
        return (*self._metadata, request_id_metadata())

    def _should_retry(self, err: grpc.RpcError, attempt: int, deadline: float) -> float | None:
        """Seconds to sleep before retrying, or None to give up."""
        if err.code() not in self.retry.retry_codes or attempt >= self.retry.attempts:  # type: ignore[attr-defined]
            return None
        pause = self.retry.backoff(attempt)
        return pause if time.monotonic() + pause < deadline else None


class VlaClient(_Base):
    """Blocking client: ``infer(Observation) -> ActionChunk``, ``metadata()``, ``close()``.

    Args:
        target: ``host:port`` or ``dns:///host:port`` (every resolved replica, round-robin).
        timeout: default deadline of one call in seconds, retries included.
        token: bearer token; None reads ``$DEXMODE_VLA_TOKEN``, "" sends none.
        image_encoding: ``raw`` (RGB8) or ``jpeg`` on the wire.
    """

    def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        metadata, attempt = self._call_metadata(), 0
        while True:
            attempt += 1
            try:
                return method(request, timeout=max(0.0, deadline - time.monotonic()), metadata=metadata)
            except grpc.RpcError as err:
                pause = self._should_retry(err, attempt, deadline)
                if pause is None:
                    raise
                time.sleep(pause)

    def infer_proto(self, request: vla_pb2.InferRequest, timeout: float | None = None) -> vla_pb2.InferResponse:
        """One ``Infer`` with a prepared request (retries included)."""
        return self._call(self._stub.Infer, request, timeout)

    def infer(
        self,
        obs: Observation,
        *,
        seed: int | None = None,
        num_steps: int = 0,
        timeout: float | None = None,
        previous_tail: Any = None,
        expected_delay_steps: int = 0,
    ) -> ActionChunk:
        """The action chunk for ``obs``; the same ``seed`` gives the same chunk (RTC: see :func:`make_request`)."""
        req = self._request(obs, seed, num_steps, previous_tail, expected_delay_steps)
        return ActionChunk.from_proto(self.infer_proto(req, timeout))

    def metadata(self, timeout: float | None = None) -> VlaMetadata:
        return VlaMetadata.from_proto(self._call(self._stub.GetMetadata, vla_pb2.GetMetadataRequest(), timeout))

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the channel connects (not the same as SERVING: check health for that)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> VlaClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncVlaClient(_Base):
    """``asyncio`` twin of :class:`VlaClient` (for the gateways' event loops)."""

    _aio = True

    async def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        metadata, attempt = self._call_metadata(), 0
        while True:
            attempt += 1
            try:
                return await method(request, timeout=max(0.0, deadline - time.monotonic()), metadata=metadata)
            except grpc.RpcError as err:
                pause = self._should_retry(err, attempt, deadline)
                if pause is None:
                    raise
                await asyncio.sleep(pause)

    async def infer_proto(self, request: vla_pb2.InferRequest, timeout: float | None = None) -> vla_pb2.InferResponse:
        return await self._call(self._stub.Infer, request, timeout)

    async def infer(
        self,
        obs: Observation,
        *,
        seed: int | None = None,
        num_steps: int = 0,
        timeout: float | None = None,
        previous_tail: Any = None,
        expected_delay_steps: int = 0,
    ) -> ActionChunk:
        req = self._request(obs, seed, num_steps, previous_tail, expected_delay_steps)
        return ActionChunk.from_proto(await self.infer_proto(req, timeout))

    async def metadata(self, timeout: float | None = None) -> VlaMetadata:
        return VlaMetadata.from_proto(await self._call(self._stub.GetMetadata, vla_pb2.GetMetadataRequest(), timeout))

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> AsyncVlaClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
