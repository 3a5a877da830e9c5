"""The DexMoDE robot driver protocol, version 1: what a vendor SDK adapter implements.

Transport: one stream socket (Unix ``unix:/path`` or TCP ``tcp:host:port``), one client (the
gateway). Framing: every message is a 4-byte big-endian unsigned length ``N`` followed by ``N``
bytes of a msgpack map. Arrays travel as raw little-endian float32 bytes (``[63]`` = 252 bytes)
in embodiment order (``services/common/embodiment.py``); images as raw RGB8 bytes.

The gateway sends requests ``{"op": str, "id": int, ...}``; the driver answers each one, in
order, with ``{"id": int, "ok": true, ...}`` or ``{"id": int, "ok": false, "error": str}``.

========== ======================================== ===================================================
op         request fields                           answer fields
========== ======================================== ===================================================
hello      protocol (1)                             protocol, robot, control_hz, joint_names [63],
                                                    lower, upper, max_delta (f32[63]), cameras [str]
reset      seed                                     state
state      -                                        state
command    target (f32[63]), seq, deadline (unix s) sent (f32[63]), late (bool: applied after deadline)
render     cameras [str], height, width             images {camera: RGB8 bytes}
bye        -                                        - (the driver closes the connection)
========== ======================================== ===================================================

``state`` is ``{"qpos", "qvel": f32[63], "force": f32[14], "tactile": f32[60], "time": robot s}``.
The robot runs on its own clock: ``command`` sets the servo targets (after the driver's own
clipping, reported back as ``sent``) and returns at once; the gateway keeps the 50 Hz deadline.
A driver that receives no command for ``watchdog_s`` (default 0.2 s) must hold its last target.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

import msgpack
import numpy as np

from services.common import embodiment as emb
from services.common.errors import DecodeError, UnavailableError
from services.robot_gateway.backends.base import RobotState

PROTOCOL_VERSION = 1
MAX_MESSAGE = 64 << 20
_LEN = struct.Struct(">I")
_F32 = np.dtype("<f4")


def f32(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype=_F32).tobytes()


def unf32(data: bytes, dim: int, name: str) -> np.ndarray:
    if not isinstance(data, bytes | bytearray) or len(data) != 4 * dim:
        raise DecodeError(name, f"expected {dim} float32 ({4 * dim} bytes)")
    return np.frombuffer(data, dtype=_F32).astype(np.float32)


def encode_state(st: RobotState) -> dict[str, Any]:
    return {"qpos": f32(st.qpos), "qvel": f32(st.qvel), "force": f32(st.force), "tactile": f32(st.tactile),
            "time": float(st.time)}  # fmt: skip


def decode_state(d: dict[str, Any]) -> RobotState:
    return RobotState(
        unf32(d["qpos"], emb.STATE_DIM, "state.qpos"), unf32(d["qvel"], emb.STATE_DIM, "state.qvel"),
        unf32(d["force"], emb.FORCE_DIM, "state.force"), unf32(d["tactile"], emb.TACTILE_DIM, "state.tactile"),
        float(d["time"]),
    )  # fmt: skip


def parse_address(address: str) -> tuple[int, Any]:
    """``unix:/path`` or ``tcp:host:port`` -> (socket family, address)."""
    if address.startswith("unix:"):
        return socket.AF_UNIX, address[5:]
    if address.startswith("tcp:"):
        host, _, port = address[4:].rpartition(":")
        return socket.AF_INET, (host or "127.0.0.1", int(port))
    raise DecodeError("address", f"expected unix:/path or tcp:host:port, got {address!r}")


def send_msg(sock: socket.socket, msg: dict[str, Any]) -> None:
    body = msgpack.packb(msg, use_bin_type=True)
    sock.sendall(_LEN.pack(len(body)) + body)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise UnavailableError("driver connection closed")
        buf += chunk
    return bytes(buf)


def recv_msg(sock: socket.socket) -> dict[str, Any]:
    (n,) = _LEN.unpack(_recv_exact(sock, _LEN.size))
    if n > MAX_MESSAGE:
        raise DecodeError("frame", f"message of {n} bytes exceeds {MAX_MESSAGE}")
    msg = msgpack.unpackb(_recv_exact(sock, n), raw=False)
    if not isinstance(msg, dict):
        raise DecodeError("frame", "expected a msgpack map")
    return msg
