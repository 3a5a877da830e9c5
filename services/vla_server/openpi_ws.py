"""An openpi-compatible websocket endpoint over the same :class:`VlaEngine` (issue 5 §6).

Robots running openpi's ``WebsocketClientPolicy`` switch over by pointing it at ``--openpi-port``.
The wire format is openpi's:

- on connect the server sends its metadata, msgpack-numpy packed;
- each binary frame from the client is one observation dict; the answer is
  ``{"actions": float32 [H, 64], "server_timing": {"infer_ms", "queue_ms", "total_ms", "batch_size",
  "prev_total_ms"}}``;
- an error is one text frame (the message) followed by a close (1008 for bad input, 1011 otherwise);
- ``GET /healthz`` answers 200 once the engine is warm, 503 before;
- with a token set, the handshake needs ``Authorization: Api-Key <token>`` (what openpi's client sends
  for ``api_key=``) or an ``Api-Key: <token>`` header; otherwise it is refused with HTTP 401.

msgpack-numpy: an ndarray travels as ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": shape}``, a numpy scalar as ``{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}``.

Observation keys are mapped to the embodiment by an :class:`OpenpiKeyMap` (see ``KEYMAPS``, or load
one from JSON with ``--openpi-keymap``). A key is looked up literally first (openpi's DROID style,
``"observation/state"``), then as a ``/``-separated path into nested dicts (ALOHA style,
``"images/cam_high"``). Images may be HWC or CHW uint8.
"""

from __future__ import annotations

import contextlib
import difflib
import hmac
import http
import json
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgpack
import numpy as np
from prometheus_client import Counter

from services.common import embodiment as emb
from services.common.errors import DecodeError, DexmodeError, NotFoundError, ValidationError
from services.common.types import Observation
from services.vla_server.engine import VlaEngine

log = logging.getLogger(__name__)

OPENPI_REQUESTS = Counter("dexmode_vla_openpi_requests", "openpi websocket inferences, by outcome", ["outcome"])
MAX_FRAME_BYTES = 64 << 20
CLOSE_BAD_INPUT = 1008  # policy violation
CLOSE_INTERNAL = 1011

# --- msgpack-numpy (openpi's wire format) ---------------------------------------------------

_WIRE_KINDS = "biuf"  # no object, void or complex arrays: nothing on the wire is pickled


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _WIRE_KINDS:
        raise TypeError(f"unsupported dtype on the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _unpack_hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        shape = tuple(int(d) for d in obj.get(b"shape", ()))
        data = obj.get(b"data", b"")
        n = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if not isinstance(data, bytes) or any(d < 0 for d in shape) or len(data) != n * dtype.itemsize:
            raise DecodeError("ndarray", f"data does not match shape {list(shape)} of {dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        return _wire_dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def _wire_dtype(value: Any) -> np.dtype:
    try:
        dtype = np.dtype(value.decode() if isinstance(value, bytes) else str(value))
    except TypeError as exc:
        raise DecodeError("ndarray.dtype", f"bad dtype {value!r}") from exc
    if dtype.kind not in _WIRE_KINDS:
        raise DecodeError("ndarray.dtype", f"unsupported dtype {dtype}")
    return dtype


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays, byte-compatible with ``openpi_client.msgpack_numpy.packb``."""
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
    """Inverse of :func:`packb`; malformed input raises :class:`DecodeError`."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook)
    except DecodeError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise DecodeError("frame", f"not msgpack-numpy ({type(exc).__name__}: {exc})") from None


# --- key mapping ----------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenpiKeyMap:
    """Where each embodiment field sits in an openpi observation dict.

    Attributes:
        images: our camera (``emb.VLA_CAMERAS``) → openpi key.
        state: key of the ``[63]`` joint positions.
        force: key of the ``[14]`` arm torques; None = never sent.
        tactile: key of the ``[60]`` fingertip wrenches; None = never sent.
        prompt: key of the instruction.
        seed: optional key of an integer noise seed (absent: the server draws one).
        num_steps: optional key of the Euler step count.
        missing_sensors: ``zeros`` fills an absent force/tactile with zeros (robots without those
            sensors); ``error`` rejects the observation.
    """

    name: str
    images: Mapping[str, str]
    state: str = "state"
    force: str | None = "force"
    tactile: str | None = "tactile"
    prompt: str = "prompt"
    seed: str = "seed"
    num_steps: str = "num_steps"
    missing_sensors: Literal["zeros", "error"] = "zeros"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [c for c in emb.VLA_CAMERAS if c not in self.images]
        if missing:
            raise ValueError(f"key map {self.name!r} has no key for cameras {missing}")
        if self.missing_sensors not in ("zeros", "error"):
            raise ValueError(f"missing_sensors must be 'zeros' or 'error', got {self.missing_sensors!r}")

    @classmethod
    def from_json(cls, path: str | Path) -> OpenpiKeyMap:
        """Load ``{"images": {"head_left": "...", ...}, "state": "...", ...}`` from a JSON file."""
        d = json.loads(Path(path).read_text())
        d.setdefault("name", Path(path).stem)
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "images": dict(self.images),
            "state": self.state,
            "force": self.force,
            "tactile": self.tactile,
            "prompt": self.prompt,
            "seed": self.seed,
            "num_steps": self.num_steps,
            "missing_sensors": self.missing_sensors,
        }

    def observation(self, d: Mapping[str, Any]) -> tuple[Observation, int | None, int]:
        """Map one openpi observation dict to ``(Observation, seed or None, num_steps)``."""
        if not isinstance(d, Mapping):
            raise ValidationError("observation", f"expected a dict, got {type(d).__name__}")
        images = {cam: _image(key, _require(d, key)) for cam, key in self.images.items()}
        prompt = _lookup(d, self.prompt)
        if isinstance(prompt, bytes):
            prompt = prompt.decode("utf-8", errors="replace")
        if not isinstance(prompt, str):
            raise ValidationError(self.prompt, f"expected a string prompt, got {type(prompt).__name__}")
        seed, steps = _lookup(d, self.seed), _lookup(d, self.num_steps)
        obs = Observation(
            images=images,
            prompt=prompt,
            state=_vector(self.state, _require(d, self.state), emb.STATE_DIM),
            force=self._sensor(d, self.force, emb.FORCE_DIM),
            tactile=self._sensor(d, self.tactile, emb.TACTILE_DIM),
        )
        return obs, None if seed is None else _int(self.seed, seed), 0 if steps is None else _int(self.num_steps, steps)

    def _sensor(self, d: Mapping[str, Any], key: str | None, dim: int) -> np.ndarray:
        value = None if key is None else _lookup(d, key)
        if value is None:
            if self.missing_sensors == "error":
                raise ValidationError(key or "sensor", "missing")
            return np.zeros(dim, np.float32)
        return _vector(key or "sensor", value, dim)


def _lookup(d: Mapping[str, Any], key: str) -> Any:
    if key in d:
        return d[key]
    node: Any = d
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _require(d: Mapping[str, Any], key: str) -> Any:
    value = _lookup(d, key)
    if value is None:
        raise ValidationError(key, f"missing (present keys: {sorted(map(str, d))})")
    return value


def _vector(key: str, value: Any, dim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (dim,):
        raise ValidationError(key, f"expected shape [{dim}], got {list(arr.shape)}")
    if arr.dtype.kind not in "fiu":
        raise ValidationError(key, f"expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValidationError(key, "contains NaN or Inf")
    return arr


def _image(key: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype != np.uint8:
        raise ValidationError(key, f"expected a uint8 image, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:
        arr = arr.transpose(1, 2, 0)  # CHW (openpi's ALOHA layout) → HWC
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValidationError(key, f"expected [H, W, 3] or [3, H, W] uint8, got {list(arr.shape)}")
    return np.ascontiguousarray(arr)


def _int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValidationError(key, f"expected an integer, got {type(value).__name__}")
    return int(value)


KEYMAPS: dict[str, OpenpiKeyMap] = {
    # openpi's bimanual (ALOHA) convention: nested "images" dict, cam_high is the head view.
    "aloha": OpenpiKeyMap(
        name="aloha",
        images={
            "head_left": "images/cam_high",
            "wrist_left": "images/cam_left_wrist",
            "wrist_right": "images/cam_right_wrist",
        },
    ),  # fmt: skip
    # DROID-style flat keys with our own camera names.
    "dexmode": OpenpiKeyMap(
        name="dexmode",
        images={cam: f"observation/images/{cam}" for cam in emb.VLA_CAMERAS},
        state="observation/state",
        force="observation/force",
        tactile="observation/tactile",
    ),
}
"""Named key maps; ``aloha`` is the default."""


def get_keymap(name_or_path: str) -> OpenpiKeyMap:
    """A named key map, or one loaded from a ``.json`` path; a typo gets the closest names."""
    if name_or_path.endswith(".json"):
        return OpenpiKeyMap.from_json(name_or_path)
    if name_or_path not in KEYMAPS:
        close = difflib.get_close_matches(name_or_path, KEYMAPS, n=3, cutoff=0.3)
        raise NotFoundError(
            f"unknown openpi key map {name_or_path!r}; did you mean {close}? (known: {sorted(KEYMAPS)})"
        )
    return KEYMAPS[name_or_path]


# --- the server -----------------------------------------------------------------------------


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
                    obs, seed, steps = self.keymap.observation(unpackb(message))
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
