"""``OpenpiServer``: the openpi-compatible websocket endpoint over a :class:`VlaEngine`.

- on connect the server sends its metadata, msgpack-numpy packed;
- each binary frame from the client is one observation dict; the answer is
  ``{"actions": float32 [H, 64], "server_timing": {"infer_ms", "queue_ms", "total_ms", "batch_size",
  "prev_total_ms"}}``;
- a control frame ``{"__ctrl__": "episode_start" | "episode_end", ...}`` (newer openpi clients send them between
  observations) is answered with one binary frame ``{"__ctrl__": kind, "ok": True}`` and runs no inference: openpi's
  client expects exactly one reply per frame it sends, and upstream openpi defines no reply of its own. Its other
  scalar fields are logged; an unknown kind is bad input;
- an error is one text frame (the message) followed by a close (1008 for bad input, 1011 otherwise);
- ``GET /healthz`` answers 200 once the engine is warm, 503 before;
- with a token set, the handshake needs ``Authorization: Api-Key <token>`` (what openpi's client sends
  for ``api_key=``) or an ``Api-Key: <token>`` header; otherwise it is refused with HTTP 401.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import logging
import time
from typing import Any

import numpy as np
from prometheus_client import Counter

from services.common import embodiment as emb
from services.common.errors import DecodeError, DexmodeError, ValidationError
from services.vla_server.engine import VlaEngine
from services.vla_server.openpi.codec import packb, unpackb
from services.vla_server.openpi.keymaps import KEYMAPS, OpenpiKeyMap

log = logging.getLogger(__name__)

OPENPI_REQUESTS = Counter("dexmode_vla_openpi_requests", "openpi websocket inferences, by outcome", ["outcome"])
MAX_FRAME_BYTES = 64 << 20
CLOSE_BAD_INPUT = 1008  # policy violation
CLOSE_INTERNAL = 1011


CTRL_KEY = "__ctrl__"
CTRL_KINDS = ("episode_start", "episode_end")
"""Control messages newer openpi clients send between observations; answered without inference."""


class OpenpiServer:
    """The websocket endpoint; shares the engine (and so the batches) with the gRPC server."""

    def __init__(
        self,
        engine: VlaEngine,
        *,
        host: str = "0.0.0.0",
        port: int = 8000,
        keymap: OpenpiKeyMap | None = None,
        token: str | None = None,
    ) -> None:
        self.engine = engine
        self.host = host
        self.port = port
        self.keymap = keymap or KEYMAPS["aloha"]
        self._token = token or None
        self._server: Any = None

    def metadata(self) -> dict[str, Any]:
        """What a client receives on connect."""
        md = self.engine.metadata()
        return {
            "server": "dexmode-vla",
            "action_names": list(md.action_names),
            "action_horizon": md.horizon,
            "action_dim": emb.ACTION_DIM,
            "cameras": list(md.cameras),
            "image_size": [md.image_height, md.image_width],
            "checkpoint_id": md.checkpoint_id,
            "preset": md.preset,
            "default_num_steps": md.default_num_steps,
            "control_hz": md.control_hz,
            "ablations": dict(md.ablations),
            "keymap": self.keymap.to_dict(),
        }

    async def start(self) -> int:
        from websockets.asyncio.server import serve

        logging.getLogger("websockets").setLevel(logging.WARNING)  # not one INFO line per /healthz probe
        self._server = await serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=MAX_FRAME_BYTES,
            process_request=self._process_request,
        )
        self.port = int(next(iter(self._server.sockets)).getsockname()[1])
        log.info("openpi websocket listening", extra={"port": self.port, "keymap": self.keymap.name})
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    def _authorized(self, headers: Any) -> bool:
        if self._token is None:
            return True
        offered = headers.get("Api-Key")
        auth = headers.get("Authorization") or ""
        if offered is None and auth.startswith("Api-Key "):
            offered = auth[len("Api-Key ") :]
        return offered is not None and hmac.compare_digest(offered.encode(), self._token.encode())

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            if self.engine.ready:
                return connection.respond(http.HTTPStatus.OK, "OK\n")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "NOT_SERVING\n")
        if not self._authorized(request.headers):
            OPENPI_REQUESTS.labels("unauthenticated").inc()
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or invalid Api-Key\n")
        return None

    async def _handler(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        await ws.send(packb(self.metadata()))
        prev_total_ms: float | None = None
        try:
            async for message in ws:
                t0 = time.monotonic()
                try:
                    if isinstance(message, str):
                        raise DecodeError("frame", "expected a binary msgpack-numpy frame, got text")
                    frame = unpackb(message)
                    if isinstance(frame, dict) and CTRL_KEY in frame:
                        await ws.send(packb(self._control(frame)))
                        continue
                    obs, seed, steps = self.keymap.observation(frame)
                    result = await self.engine.submit(obs, seed=seed, num_steps=steps)
                except Exception as exc:
                    with contextlib.suppress(ConnectionClosed):
                        await self._fail(ws, exc)
                    return
                timing = result.timing
                server_timing = {
                    "infer_ms": timing.infer_ms,
                    "queue_ms": timing.queue_ms,
                    "total_ms": 1e3 * (time.monotonic() - t0),
                    "batch_size": timing.batch_size,
                }
                if prev_total_ms is not None:
                    server_timing["prev_total_ms"] = prev_total_ms
                await ws.send(packb({"actions": np.asarray(result.chunk.actions), "server_timing": server_timing}))
                OPENPI_REQUESTS.labels("ok").inc()
                prev_total_ms = 1e3 * (time.monotonic() - t0)
        except ConnectionClosed:
            return

    def _control(self, frame: dict) -> dict:
        """An openpi client's ``__ctrl__`` message (``episode_start`` / ``episode_end``): acknowledged and logged; the
        policy keeps no per-episode state, so nothing else changes."""
        kind = frame[CTRL_KEY]
        if kind not in CTRL_KINDS:
            raise DecodeError(CTRL_KEY, f"expected one of {list(CTRL_KINDS)}, got {kind!r}")
        fields = {
            str(k).strip("_"): v for k, v in frame.items() if k != CTRL_KEY and isinstance(v, str | int | float | bool)
        }
        log.info("openpi %s", kind, extra={"ctrl": fields})  # nested: a client's "__msg__" must not clash with logging
        OPENPI_REQUESTS.labels(str(kind)).inc()
        return {"__ctrl__": kind, "ok": True}

    async def _fail(self, ws: Any, exc: BaseException) -> None:
        bad_input = isinstance(exc, DecodeError | ValidationError)
        if bad_input or isinstance(exc, DexmodeError | TimeoutError):
            text = f"{type(exc).__name__}: {exc}"
        else:
            log.exception("openpi inference failed")
            text = f"internal error: {type(exc).__name__}"
        OPENPI_REQUESTS.labels("bad_input" if bad_input else "error").inc()
        await ws.send(text)
        await ws.close(
            code=CLOSE_BAD_INPUT if bad_input else CLOSE_INTERNAL, reason=text.encode()[:120].decode(errors="ignore")
        )
