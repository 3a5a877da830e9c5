"""The teleop gateway's HTTP side: the device WebSocket, the VR view and its WebSocket, probes, status, metrics.

Everything runs on one event loop (uvicorn's); the device gRPC service (``grpc_devices``) is started on the same
loop by the app's lifespan, so both transports call the one :class:`~services.teleop_gateway.core.TeleopCore`
without locks.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse

from services.common.clients.robot import RobotGatewayClient
from services.common.errors import ConflictError, DecodeError, DexmodeError, UnavailableError
from services.teleop_gateway.config import TeleopConfig
from services.teleop_gateway.core import Outbox, Session, TeleopCore
from services.teleop_gateway.link import RobotLink
from services.teleop_gateway.readings import Hello, decode_frame, encode_frame, parse_message

log = logging.getLogger(__name__)
STATIC = Path(__file__).with_name("static")
TEXT_FRAMES = "text frames are not part of the protocol; send msgpack in binary frames"
VIEW_CAMERAS = ("head_left", "head_right")
"""The stereo pair the VR view shows, by the index its binary frames carry."""


def _authorized(ws: WebSocket, token: str | None) -> bool:
    if not token:
        return True
    header = ws.headers.get("authorization", "")
    return header == f"Bearer {token}" or ws.query_params.get("token") == token


def _seq_of(obj: Any) -> int | None:
    seq = obj.get("seq") if isinstance(obj, dict) else None
    return seq if isinstance(seq, int) else None


def create_app(cfg: TeleopConfig, robot: RobotGatewayClient | None = None) -> FastAPI:
    """The app; its lifespan builds the core and the robot link on the serving loop and starts device gRPC."""
    from services.teleop_gateway.grpc_devices import start_device_grpc

    state: dict[str, Any] = {}

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        client = robot or RobotGatewayClient(cfg.robot_url, cfg.robot_grpc, token=cfg.robot_token)
        core_box: list[TeleopCore] = []
        link = RobotLink(
            client, lambda fb: core_box[0].on_feedback(fb), lambda s, r: core_box[0].on_link(s, r), cfg.reconnect_s
        )
        core = TeleopCore(cfg, link, asyncio.get_running_loop())
        core_box.append(core)
        state["core"], state["client"] = core, client
        grpc_server = await start_device_grpc(core, cfg)
        state["grpc_port"] = grpc_server.port
        log.info("teleop gateway: HTTP :%d, device gRPC :%d, robot %s", cfg.port, grpc_server.port, cfg.robot_url)
        try:
            yield
        finally:
            await grpc_server.shutdown(1.0)
            link.close()
            for outbox in list(core.viewers):
                outbox.close()
            if robot is None:
                client.close()

    app = FastAPI(title="DexMoDE teleop gateway", version="1", lifespan=lifespan)
    app.state.teleop = state

    @app.get("/", include_in_schema=False)
    def view_page() -> FileResponse:
        return FileResponse(STATIC / "view.html", media_type="text/html")

    @app.get("/static/{name}", include_in_schema=False)
    def static_file(name: str) -> Any:
        path = (STATIC / name).resolve()
        if path.parent != STATIC.resolve() or not path.is_file():
            return JSONResponse({"title": "not found", "status": 404}, status_code=404)
        return FileResponse(path)

    @app.get("/healthz")
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz")
    def readyz() -> Any:
        try:
            state["core"].link.limits()
        except DexmodeError as exc:
            return JSONResponse({"status": "unavailable", "detail": str(exc)}, status_code=503)
        return {"status": "ok"}

    @app.get("/v1/status")
    def status() -> Any:
        return state["core"].status() | {"grpc_port": state["grpc_port"]}

    @app.get("/metrics", response_class=PlainTextResponse)
    def metrics() -> str:
        return render_metrics(state["core"])

    @app.websocket("/v1/devices")
    async def devices(ws: WebSocket) -> None:
        if not _authorized(ws, cfg.token):
            await ws.close(code=4401, reason="unauthorized")
            return
        await ws.accept()
        await device_session(ws, state["core"])

    @app.websocket("/v1/view")
    async def view(ws: WebSocket) -> None:
        if not _authorized(ws, cfg.token):
            await ws.close(code=4401, reason="unauthorized")
            return
        await ws.accept()
        await view_session(ws, state["core"], cfg.view_hz)

    return app


async def device_session(ws: WebSocket, core: TeleopCore) -> None:
    """One device over WebSocket: ``hello``, then readings in and feedback out until either side leaves."""
    session: Session | None = None
    sender: asyncio.Task[None] | None = None
    try:
        hello = await _hello(ws, core)
        if hello is None:
            return
        try:
            session = core.connect(hello)
        except ConflictError as exc:
            await ws.send_bytes(encode_frame(core.error(None, exc, code=409)))
            await ws.close(code=4409, reason="refused")
            return
        except UnavailableError as exc:
            await ws.send_bytes(encode_frame(core.error(None, exc, code=503)))
            await ws.close(code=4503, reason="robot unavailable")
            return
        await core.wait_link()  # welcome says `link: up` once readings reach the robot
        session.outbox.greet(core.welcome(session))
        sender = asyncio.ensure_future(_send_loop(ws, core, session))
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            data = msg.get("bytes")
            obj: Any = None
            try:
                if data is None:
                    raise DecodeError("frame", TEXT_FRAMES)
                obj = decode_frame(data)
                core.reading(session, obj)
            except DexmodeError as exc:
                session.outbox.control(core.error(session, exc, _seq_of(obj)))
    except WebSocketDisconnect:
        pass
    finally:
        if session is not None:
            core.disconnect(session)
        if sender is not None:
            sender.cancel()


async def _hello(ws: WebSocket, core: TeleopCore) -> Hello | None:
    """The first message must be a ``hello``; anything else is answered and the connection closed."""
    msg = await ws.receive()
    if msg["type"] == "websocket.disconnect":
        return None
    try:
        data = msg.get("bytes")
        if data is None:
            raise DecodeError("frame", TEXT_FRAMES)
        hello = parse_message(decode_frame(data))
        if not isinstance(hello, Hello):
            raise DecodeError("type", "the first message must be a hello")
        return hello
    except DexmodeError as exc:
        await ws.send_bytes(encode_frame(core.error(None, exc)))
        await ws.close(code=4400, reason="expected hello")
        return None


async def _send_loop(ws: WebSocket, core: TeleopCore, session: Session) -> None:
    with contextlib.suppress(WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
        while (item := await session.outbox.get()) is not None:
            kind, value = item
            msg = value if kind == "control" else core.render(session, value)
            await ws.send_bytes(encode_frame(msg))


async def view_session(ws: WebSocket, core: TeleopCore, view_hz: float) -> None:
    """The VR view: JSON telemetry at ``view_hz`` (text frames) and each new stereo frame (binary frames: one
    byte for the camera's index in :data:`VIEW_CAMERAS`, then the JPEG)."""
    outbox = Outbox()
    core.viewers.add(outbox)
    sent_version, next_at = 0, 0.0
    closed = asyncio.ensure_future(_until_closed(ws))
    try:
        await ws.send_text(json.dumps(_view_status(core)))
        while not closed.done():
            getter = asyncio.ensure_future(outbox.get())
            await asyncio.wait((getter, closed), return_when=asyncio.FIRST_COMPLETED)
            if not getter.done():
                getter.cancel()
                break
            item = getter.result()
            if item is None:
                break
            tick = item[1]
            if tick.frames_version > sent_version:
                for cam, jpeg in tick.frames.items():
                    if cam in VIEW_CAMERAS:
                        await ws.send_bytes(bytes([VIEW_CAMERAS.index(cam)]) + jpeg)
                sent_version = tick.frames_version
            now = time.monotonic()
            if now >= next_at:
                next_at = now + 1.0 / view_hz
                await ws.send_text(json.dumps({**tick.fields, **_view_status(core)}))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        core.viewers.discard(outbox)
        closed.cancel()


async def _until_closed(ws: WebSocket) -> None:
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass


def _view_status(core: TeleopCore) -> dict[str, Any]:
    st = core.station
    return {
        "view": "status", "station": st.name if st else None, "operator": st.operator if st else None,
        "devices": sorted(st.sessions) if st else [], "pedals": core.pedals, "link_state": core.link.state,
        "link_reason": core.link.reason, "clamped_total": st.retargeter.clamped if st else 0,
    }  # fmt: skip


def render_metrics(core: TeleopCore) -> str:
    """Prometheus text exposition of the gateway's counters."""
    st = core.station
    lines = [
        "# HELP dexmode_teleop_readings_total Device readings received.",
        "# TYPE dexmode_teleop_readings_total counter",
        f"dexmode_teleop_readings_total {core.counters['readings']}",
        "# HELP dexmode_teleop_forwarded_total Robot commands forwarded.",
        "# TYPE dexmode_teleop_forwarded_total counter",
        f"dexmode_teleop_forwarded_total {core.counters['forwarded']}",
        "# HELP dexmode_teleop_errors_total Device messages answered with an error.",
        "# TYPE dexmode_teleop_errors_total counter",
        f"dexmode_teleop_errors_total {core.counters['errors']}",
        "# HELP dexmode_teleop_refused_total Devices refused (another station holds the robot).",
        "# TYPE dexmode_teleop_refused_total counter",
        f"dexmode_teleop_refused_total {core.counters['refused']}",
        "# HELP dexmode_teleop_dropped_total Readings not forwarded because the robot link was down.",
        "# TYPE dexmode_teleop_dropped_total counter",
        f"dexmode_teleop_dropped_total {core.counters['dropped']}",
        "# HELP dexmode_teleop_clamped_total Retargeted joint values clamped to the robot's limits (station).",
        "# TYPE dexmode_teleop_clamped_total counter",
        f"dexmode_teleop_clamped_total {st.retargeter.clamped if st else 0}",
        "# HELP dexmode_teleop_ticks_total Robot feedback ticks received.",
        "# TYPE dexmode_teleop_ticks_total counter",
        f"dexmode_teleop_ticks_total {core.ticks}",
        "# HELP dexmode_teleop_link_up The robot link is up.",
        "# TYPE dexmode_teleop_link_up gauge",
        f"dexmode_teleop_link_up {int(core.link.state == 'up')}",
        "# HELP dexmode_teleop_devices Connected devices.",
        "# TYPE dexmode_teleop_devices gauge",
        f"dexmode_teleop_devices {len(st.sessions) if st else 0}",
    ]
    return "\n".join(lines) + "\n"
