"""Typed client of one robot gateway (DESIGN §3, §4): REST episodes and the Teleop stream; no torch, no MuJoCo.

    client = RobotGatewayClient("http://127.0.0.1:8080", "127.0.0.1:50071")
    episode = client.create_episode({"task": "tabletop_pick", "instruction": "pick up the apple"})
    client.get_episode(episode["id"])["step"]
    with client.teleop() as stream:           # one RobotGatewayService.Teleop stream
        stream.send(TeleopCommand(seq=1, targets=TeleopTargets(arm=arm)))
        fb = stream.recv(timeout=1.0)         # the next Feedback, in arrival order
    client.stop_episode(episode["id"])

REST uses only the standard library (``urllib``). Failures become domain errors with one-line messages: 404 ->
NotFoundError, 409 -> ConflictError, 422 -> ValidationError, 503 or an unreachable gateway -> UnavailableError;
on the stream INVALID_ARGUMENT -> ValidationError, FAILED_PRECONDITION (the robot already has an operator
stream) -> ConflictError and UNAVAILABLE / DEADLINE_EXCEEDED -> UnavailableError.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request
from typing import Any

import grpc

from services.common.clients.teleop_stream import TeleopStream
from services.common.errors import ConflictError, DexmodeError, NotFoundError, UnavailableError, ValidationError
from services.common.proto_gen.dexmode.v1 import robot_pb2_grpc
from services.common.tls import load_tls, open_channel

DEFAULT_REST_URL = "http://127.0.0.1:8080"
DEFAULT_GRPC_TARGET = "127.0.0.1:50071"


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _http_error(what: str, status: int, body: Any) -> DexmodeError:
    """The domain error for an HTTP error answer; the message is ``<what> answered <status>: <detail>``."""
    detail = body.get("detail") if isinstance(body, dict) else None
    head, detail = f"{what} answered {status}", _one_line(detail if detail is not None else body)
    if status == 404:
        return NotFoundError(f"{head}: {detail}")
    if status == 409:
        return ConflictError(f"{head}: {detail}")
    if status in (400, 422):
        return ValidationError(head, detail)
    if status == 503:
        return UnavailableError(f"{head}: {detail}")
    return DexmodeError(f"{head}: {detail}")


TOKEN_ENV = "DEXMODE_ROBOT_TOKEN"
"""Environment variable holding the gateway's bearer token, read by the gateway and (by default) this client."""


class RobotGatewayClient:
    """Client of one robot gateway: its REST API and its Teleop gRPC stream.

    Args:
        rest_url: base URL of the REST API, e.g. ``http://127.0.0.1:8080``.
        grpc_target: ``HOST:PORT`` of the Teleop gRPC server (None: no stream calls); the channel opens lazily.
        timeout: seconds per REST call.
        token: bearer token sent with every REST and Teleop call; None reads ``$DEXMODE_ROBOT_TOKEN``, "" sends none.
    """

    def __init__(
        self,
        rest_url: str = DEFAULT_REST_URL,
        grpc_target: str | None = DEFAULT_GRPC_TARGET,
        timeout: float = 10.0,
        token: str | None = None,
    ) -> None:
        self.rest_url = rest_url.rstrip("/")
        self.grpc_target = grpc_target
        self.timeout = timeout
        token = os.environ.get(TOKEN_ENV) if token is None else token
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._headers = {"content-type": "application/json", **dict(self._metadata)}
        self._channel: grpc.Channel | None = None

    # --- REST ---------------------------------------------------------------------------------

    def request(self, method: str, path: str, body: Any = None, timeout: float | None = None) -> Any:
        """One REST call; returns the decoded JSON body of a 2xx answer, else raises the domain error."""
        what = f"{method} {path}"
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.rest_url + path, data=data, method=method, headers=self._headers)
        try:
            with urllib.request.urlopen(req, timeout=timeout or self.timeout) as resp:  # noqa: S310 (a configured URL)
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as err:
            raw = err.read()
            try:
                answer: Any = json.loads(raw or b"null")
            except ValueError:
                answer = raw.decode(errors="replace")
            raise _http_error(what, err.code, answer) from None
        except (urllib.error.URLError, OSError) as err:  # refused, reset, timed out
            reason = getattr(err, "reason", err)
            raise UnavailableError(f"{what}: robot gateway {self.rest_url} unreachable: {_one_line(reason)}") from None

    def create_episode(self, spec: dict[str, Any]) -> dict[str, Any]:
        """``POST /v1/episodes``: start an episode from a body like ``{"task": ..., "instruction": ...}``."""
        return self.request("POST", "/v1/episodes", spec)

    def get_episode(self, episode_id: str) -> dict[str, Any]:
        """``GET /v1/episodes/{id}``: status, step and metrics of one episode."""
        return self.request("GET", f"/v1/episodes/{episode_id}")

    def list_episodes(self) -> list[dict[str, Any]]:
        """``GET /v1/episodes``: the episodes this gateway remembers, newest last."""
        return list(self.request("GET", "/v1/episodes")["episodes"])

    def stop_episode(self, episode_id: str) -> dict[str, Any]:
        """``POST /v1/episodes/{id}/stop``: stop after the current tick; returns the final snapshot."""
        return self.request("POST", f"/v1/episodes/{episode_id}/stop")

    def estop(self, reason: str = "") -> dict[str, Any]:
        """``POST /v1/estop``: hold the robot and refuse new episodes until :meth:`reset_estop`."""
        return self.request("POST", "/v1/estop", {"reason": reason})

    def reset_estop(self) -> dict[str, Any]:
        """``POST /v1/estop/reset``."""
        return self.request("POST", "/v1/estop/reset")

    def robot_state(self) -> dict[str, Any]:
        """``GET /v1/robot/state``: the newest robot state, the e-stop, the active episode and the backend's facts
        (``backend``, ``clock``, ``control_hz``, ``scene`` when it serves one)."""
        return self.request("GET", "/v1/robot/state")

    def limits(self) -> dict[str, list[Any]]:
        """``GET /v1/robot/limits``: ``{joints [63] names, lower, upper (rad), max_delta (rad per tick)}``."""
        return dict(self.request("GET", "/v1/robot/limits"))

    def ready(self) -> bool:
        """``GET /readyz`` answers 200 (the backend is connected)."""
        try:
            self.request("GET", "/readyz", timeout=min(self.timeout, 2.0))
        except DexmodeError:
            return False
        return True

    # --- Teleop gRPC --------------------------------------------------------------------------

    def _stub(self) -> robot_pb2_grpc.RobotGatewayServiceStub:
        if self.grpc_target is None:
            raise UnavailableError("this client has no Teleop gRPC target")
        if self._channel is None:
            self._channel = open_channel(self.grpc_target, (), load_tls())
        return robot_pb2_grpc.RobotGatewayServiceStub(self._channel)

    def teleop(self, timeout: float | None = None, buffer: int = 256, decode_images: bool = True) -> TeleopStream:
        """Open one Teleop stream (use as a context manager); ``timeout`` bounds the whole stream's life.

        ``decode_images`` False keeps the frames as the JPEG bytes they arrive in (``Feedback.jpeg``).
        """
        return TeleopStream(self._stub(), self._metadata, timeout, buffer, decode_images)

    def wait_grpc_ready(self, timeout: float = 5.0) -> None:
        """Block until the Teleop channel is connected or raise UnavailableError."""
        self._stub()
        assert self._channel is not None
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise UnavailableError(f"robot gateway {self.grpc_target} not reachable within {timeout}s") from None

    def close(self) -> None:
        if self._channel is not None:
            self._channel.close()
            self._channel = None

    def __enter__(self) -> RobotGatewayClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
