"""Typed client of ``dexmode.v1.CopilotService`` (DESIGN §3): no torch, no MuJoCo.

    client = CopilotClient("127.0.0.1:50061")
    client.list_skills()                      # [SkillInfo(name="rotate", axes=("z+", "z-"), ...), ...]
    cmd = client.act(hand_obs)                # stateless step (history = this observation repeated)
    with client.control() as hand:            # one bidirectional stream for one engaged hand
        cmd = hand.step(hand_obs)             # the server keeps the 3-step history of this stream

gRPC failures become domain errors: INVALID_ARGUMENT -> ValidationError, NOT_FOUND -> NotFoundError,
UNAVAILABLE / DEADLINE_EXCEEDED -> UnavailableError. A ``dns:///`` target is balanced round-robin over its
replicas. Every call, and every ``Control`` stream, carries ``x-request-id`` metadata: the id given, else the
one bound with ``services.common.net.request_id_scope``, else a fresh one.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType

import grpc

from services.common.errors import DexmodeError, NotFoundError, UnavailableError, ValidationError
from services.common.net import REQUEST_ID_KEY, balanced_channel_options, request_id_metadata
from services.common.proto_gen.dexmode.v1 import copilot_pb2, copilot_pb2_grpc
from services.common.tls import load_tls, open_channel
from services.common.types import HandCommand, HandObservation

_CLOSE = object()


@dataclass(frozen=True)
class SkillInfo:
    """One served skill, as ``ListSkills`` reports it."""

    name: str
    axes: tuple[str, ...]
    control_hz: float
    checkpoint_id: str
    history: int
    action_scale: float

    @classmethod
    def from_proto(cls, msg: copilot_pb2.SkillInfo) -> SkillInfo:
        return cls(
            name=msg.name,
            axes=tuple(msg.axes),
            control_hz=float(msg.control_hz),
            checkpoint_id=msg.checkpoint_id,
            history=int(msg.history),
            action_scale=float(msg.action_scale),
        )


def _domain_error(err: grpc.RpcError) -> DexmodeError:
    code = err.code() if hasattr(err, "code") else None
    details = err.details() if hasattr(err, "details") else str(err)
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return ValidationError("request", details or "invalid argument")
    if code == grpc.StatusCode.NOT_FOUND:
        return NotFoundError(details)
    if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED):
        return UnavailableError(f"{code.name}: {details}")
    return DexmodeError(f"{code.name if code else 'UNKNOWN'}: {details}")


TOKEN_ENV = "DEXMODE_COPILOT_TOKEN"
"""Environment variable holding the bearer token, read by both the server and (by default) the client."""


class CopilotClient:
    """Client of one copilot server (or a ``dns:///`` target balanced round-robin).

    Args:
        target: ``HOST:PORT`` or any gRPC target.
        timeout: per-call deadline in seconds for unary calls.
        token: bearer token sent as ``authorization`` metadata; None reads ``$DEXMODE_COPILOT_TOKEN``, "" sends none.
    """

    def __init__(self, target: str, timeout: float = 2.0, token: str | None = None) -> None:
        self.target = target
        self.timeout = timeout
        token = os.environ.get(TOKEN_ENV) if token is None else token
        self._metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = open_channel(target, balanced_channel_options(), load_tls())
        self._stub = copilot_pb2_grpc.CopilotServiceStub(self._channel)

    def list_skills(self) -> list[SkillInfo]:
        try:
            resp = self._stub.ListSkills(copilot_pb2.ListSkillsRequest(), timeout=self.timeout, metadata=self._md())
        except grpc.RpcError as err:
            raise _domain_error(err) from None
        return [SkillInfo.from_proto(s) for s in resp.skills]

    def act(self, obs: HandObservation, timeout: float | None = None) -> HandCommand:
        """One stateless step: the server fills the history with this observation."""
        try:
            resp = self._stub.Act(obs.to_proto(), timeout=timeout or self.timeout, metadata=self._md())
        except grpc.RpcError as err:
            raise _domain_error(err) from None
        return HandCommand.from_proto(resp)

    def control(self, timeout: float | None = None, request_id: str | None = None) -> HandControl:
        """Open one ``Control`` stream for one engaged hand (use as a context manager); one request id per stream."""
        return HandControl(self._stub, self._md(request_id), timeout)

    def _md(self, request_id: str | None = None) -> tuple[tuple[str, str], ...]:
        return (*self._metadata, request_id_metadata(request_id))

    def wait_ready(self, timeout: float = 5.0) -> None:
        """Block until the channel is connected or raise UnavailableError."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise UnavailableError(f"copilot server {self.target} not reachable within {timeout}s") from None

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> CopilotClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class HandControl:
    """A ``Control`` stream for one hand: ``step(obs)`` sends one observation and waits for its command.

    The server keeps this stream's 3-step history; closing the stream and opening a new one starts fresh.
    """

    def __init__(self, stub: copilot_pb2_grpc.CopilotServiceStub, metadata: tuple, timeout: float | None) -> None:
        self.request_id = dict(metadata).get(REQUEST_ID_KEY, "")
        """The ``x-request-id`` this stream was opened with."""
        self._requests: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._call = stub.Control(self._iter_requests(), metadata=metadata, timeout=timeout)
        self._closed = False

    def _iter_requests(self) -> Iterator[copilot_pb2.HandObservation]:
        while True:
            item = self._requests.get()
            if item is _CLOSE:
                return
            yield item  # type: ignore[misc]

    def step(self, obs: HandObservation) -> HandCommand:
        """Send one observation and return the command that answers it."""
        if self._closed:
            raise UnavailableError("control stream is closed")
        with self._lock:
            self._requests.put(obs.to_proto())
            try:
                resp = next(self._call)
            except grpc.RpcError as err:
                self._closed = True
                raise _domain_error(err) from None
            except StopIteration:
                self._closed = True
                raise UnavailableError("control stream ended by the server") from None
        return HandCommand.from_proto(resp)

    def close(self) -> None:
        """Half-close the stream; the server drops this stream's history."""
        if not self._closed:
            self._closed = True
            self._requests.put(_CLOSE)
            self._call.cancel()

    def __enter__(self) -> HandControl:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
