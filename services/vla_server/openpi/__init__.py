"""An openpi-compatible websocket endpoint over the same :class:`VlaEngine` as the gRPC server.

Robots running openpi's ``WebsocketClientPolicy`` switch over by pointing it at ``--openpi-port``.

Modules: ``codec`` (msgpack-numpy, openpi's wire format), ``keymaps`` (openpi observation dict →
``Observation``; named maps in ``KEYMAPS``), ``server`` (``OpenpiServer``: metadata, inference,
errors, ``/healthz``, ``Api-Key`` auth).
"""

from services.vla_server.openpi.codec import packb, unpackb
from services.vla_server.openpi.keymaps import KEYMAPS, OpenpiKeyMap, get_keymap
from services.vla_server.openpi.server import (
    CLOSE_BAD_INPUT,
    CLOSE_INTERNAL,
    MAX_FRAME_BYTES,
    OPENPI_REQUESTS,
    OpenpiServer,
)

__all__ = [
    "CLOSE_BAD_INPUT",
    "CLOSE_INTERNAL",
    "KEYMAPS",
    "MAX_FRAME_BYTES",
    "OPENPI_REQUESTS",
    "OpenpiKeyMap",
    "OpenpiServer",
    "get_keymap",
    "packb",
    "unpackb",
]
