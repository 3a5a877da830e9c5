"""Small network helpers shared by the servers, the clients, the launcher, tests and benchmarks.

Request ids: a caller binds one to the work it starts (:func:`request_id_scope`); every DexMoDE gRPC client
sends the current one as ``x-request-id`` metadata (a fresh one when none is bound), the server binds the id
it received for the length of the call, echoes it in the trailing metadata, and the JSON log formatter adds
it to every record logged meanwhile. One id so follows a chunk from the gateway's episode log into the
server's logs.
"""

from __future__ import annotations

import contextlib
import json
import socket
import uuid
from collections.abc import Iterable, Iterator
from contextvars import ContextVar
from typing import Any

REQUEST_ID_KEY = "x-request-id"
"""The gRPC metadata key (lower case, as gRPC requires) carrying a request id."""
MAX_REQUEST_ID_CHARS = 64
"""A longer received id is cut to this: ids come from the network and land in logs."""

_REQUEST_ID: ContextVar[str | None] = ContextVar("dexmode_request_id", default=None)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it; bind soon, another process may take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def balanced_channel_options(max_message_bytes: int | None = None) -> list[tuple[str, Any]]:
    """Client channel options: round-robin over every address the target resolves to, retries, keepalive.

    With a ``dns:///name:port`` target each replica behind ``name`` gets a share of the calls; the servers cap
    connection age (``ServerOptions.max_connection_age_s``), and each reconnect re-resolves the name, so
    replicas added later are found too.
    """
    options: list[tuple[str, Any]] = [
        ("grpc.service_config", json.dumps({"loadBalancingConfig": [{"round_robin": {}}]})),
        ("grpc.enable_retries", 1),
        ("grpc.keepalive_time_ms", 30_000),
    ]
    if max_message_bytes is not None:
        options += [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
        ]
    return options


def new_request_id() -> str:
    """A fresh request id: 16 hex digits of a uuid4."""
    return uuid.uuid4().hex[:16]


def current_request_id() -> str | None:
    """The request id bound to the running call or thread, if any."""
    return _REQUEST_ID.get()


@contextlib.contextmanager
def request_id_scope(request_id: str | None = None) -> Iterator[str]:
    """Bind ``request_id`` (a fresh one when None) to the code inside; yields it."""
    rid = request_id or new_request_id()
    token = _REQUEST_ID.set(rid)
    try:
        yield rid
    finally:
        with contextlib.suppress(ValueError):  # an async generator finalised in another context
            _REQUEST_ID.reset(token)


def request_id_metadata(request_id: str | None = None) -> tuple[str, str]:
    """The ``(x-request-id, id)`` metadata pair: ``request_id``, else the bound one, else a fresh one."""
    return REQUEST_ID_KEY, request_id or current_request_id() or new_request_id()


def request_id_from(metadata: Iterable[tuple[str, Any]] | None) -> str | None:
    """The request id in received metadata: printable ASCII, at most :data:`MAX_REQUEST_ID_CHARS`; None if absent."""
    for key, value in metadata or ():
        if key == REQUEST_ID_KEY:
            text = value.decode("ascii", "replace") if isinstance(value, bytes) else str(value)
            text = "".join(c for c in text[:MAX_REQUEST_ID_CHARS] if c.isascii() and c.isprintable())
            return text or None
    return None
