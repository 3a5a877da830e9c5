"""REST adapter of DESIGN §4 (FastAPI): validate, convert, call the core, map errors to RFC 7807 bodies.

No logic lives here; every route is one call into :class:`GatewayCore`.
"""

from __future__ import annotations

import hmac
from typing import Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.common import embodiment as emb
from services.common.errors import ConflictError, DexmodeError, NotFoundError, UnavailableError, ValidationError
from services.common.skills import SKILL_NAMES
from services.robot_gateway.api_models import (
    PROBLEM,
    EpisodeList,
    EpisodeView,
    EstopState,
    Problem,
    RobotLimits,
    RobotStateView,
    Status,
    problems,
)
from services.robot_gateway.config import EpisodeSpec
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.metrics import render_metrics

SkillName = Literal[SKILL_NAMES]  # type: ignore[valid-type]  # the registry's names: an enum in the OpenAPI document
CameraName = Literal[emb.CAMERAS]  # type: ignore[valid-type]
_STATUS = {ValidationError: 422, NotFoundError: 404, ConflictError: 409, UnavailableError: 503}


class PolicyOptions(BaseModel):
    """Per-episode policy options; unset fields take the task's defaults."""

    model_config = ConfigDict(extra="forbid")
    copilot_hand: Literal["left", "right"] | None = None
    skill: SkillName | None = None  # type: ignore[valid-type]
    axis: str | None = Field(default=None, pattern=r"^[xyz][+-]$")
    chunk_threshold: int = Field(default=25, ge=1, le=10_000)
    temporal_ensemble: bool = False
    trigger_release_ticks: int = Field(default=10, ge=1, le=10_000)
    num_steps: int = Field(default=0, ge=0, le=100)
    real_time_chunking: bool = False


class EpisodeCreate(BaseModel):
    """Body of ``POST /v1/episodes``."""

    model_config = ConfigDict(extra="forbid")
    task: str = Field(..., min_length=1, max_length=200)
    instruction: str = Field(default="", max_length=2000)
    mode: Literal["autonomous", "teleop", "shared"] = "autonomous"
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    max_steps: int = Field(default=500, ge=1, le=10_000_000)
    policy: PolicyOptions = Field(default_factory=lambda: PolicyOptions())
    cameras: list[CameraName] | None = Field(  # type: ignore[valid-type]
        default=None, max_length=len(emb.CAMERAS), description="cameras to log (default: the gateway's)"
    )
    image_hz: float | None = Field(default=None, gt=0, description="their rate, at most the control rate")

    def to_spec(self) -> EpisodeSpec:
        cameras = tuple(self.cameras) if self.cameras is not None else None
        return EpisodeSpec(task=self.task, instruction=self.instruction, mode=self.mode, seed=self.seed,
                           max_steps=self.max_steps, cameras=cameras, image_hz=self.image_hz,
                           **self.policy.model_dump())  # fmt: skip


class EstopBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str = Field(default="", max_length=500)


def problem(status: int, title: str, detail: str, **extra: Any) -> JSONResponse:
    """An RFC 7807 problem body."""
    body = {"type": f"https://dexmode.dev/problems/{status}", "title": title, "status": status, "detail": detail}
    return JSONResponse({**body, **extra}, status_code=status, media_type=PROBLEM)


def _declare_problem_schema(app: FastAPI) -> None:
    """Put :class:`Problem` into the OpenAPI components the routes' problem responses refer to."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            doc.setdefault("components", {}).setdefault("schemas", {})["Problem"] = Problem.model_json_schema()
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _install_errors(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()
        ]
        detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors)
        return problem(422, "Invalid request", detail, errors=errors)

    @app.exception_handler(DexmodeError)
    async def _domain(_: Request, exc: DexmodeError) -> JSONResponse:
        status = next((s for t, s in _STATUS.items() if isinstance(exc, t)), 400)
        return problem(status, type(exc).__name__, str(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem(exc.status_code, "HTTP error", str(exc.detail))


OPEN_PATHS = frozenset({"/healthz", "/readyz"})
"""Probes answer without the token (orchestrators call them); everything else needs it when one is set."""


def _install_auth(app: FastAPI, token: str) -> None:
    expected = f"Bearer {token}".encode()

    @app.middleware("http")
    async def _bearer(request: Request, call_next: Any) -> Any:
        if request.url.path in OPEN_PATHS:
            return await call_next(request)
        given = request.headers.get("authorization", "").encode()
        if not hmac.compare_digest(given, expected):
            reply = problem(401, "Unauthorized", "missing or wrong bearer token (authorization: Bearer <token>)")
            reply.headers["WWW-Authenticate"] = "Bearer"
            return reply
        return await call_next(request)


def create_app(core: GatewayCore, token: str | None = None) -> FastAPI:
    """The REST app over ``core``; with ``token``, every route but the probes needs ``authorization: Bearer``."""
    app = FastAPI(title="DexMoDE robot gateway", version="1", description="Episode control (DESIGN §4).")
    _install_errors(app)
    auth = (401,) if token else ()
    if token:
        _install_auth(app, token)

    @app.post("/v1/episodes", status_code=201, response_model=EpisodeView, responses=problems(*auth, 409, 422, 503))
    def create_episode(body: EpisodeCreate) -> dict[str, Any]:
        return core.create_episode(body.to_spec())

    @app.get("/v1/episodes", response_model=EpisodeList, responses=problems(*auth))
    def list_episodes() -> dict[str, Any]:
        return {"episodes": core.list_episodes()}

    @app.get("/v1/episodes/{episode_id}", response_model=EpisodeView, responses=problems(*auth, 404, 422))
    def get_episode(episode_id: str) -> dict[str, Any]:
        return core.get_episode(episode_id)

    @app.post("/v1/episodes/{episode_id}/stop", response_model=EpisodeView, responses=problems(*auth, 404, 422))
    def stop_episode(episode_id: str) -> dict[str, Any]:
        return core.stop_episode(episode_id)

    @app.post("/v1/estop", response_model=EstopState, responses=problems(*auth, 422))
    def estop(body: EstopBody | None = None) -> dict[str, Any]:
        return core.estop(body.reason if body else "")

    @app.post("/v1/estop/reset", response_model=EstopState, responses=problems(*auth))
    def estop_reset() -> dict[str, Any]:
        return core.reset_estop()

    @app.get("/v1/robot/state", response_model=RobotStateView, responses=problems(*auth))
    def robot_state() -> dict[str, Any]:
        return core.robot_state()

    @app.get("/v1/robot/limits", response_model=RobotLimits, responses=problems(*auth, 503))
    def robot_limits() -> dict[str, Any]:
        return core.robot_limits()

    @app.get("/healthz", response_model=Status)
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", response_model=Status, responses=problems(503))
    def readyz() -> Any:
        ok, why = core.ready()
        return {"status": "ready"} if ok else problem(503, "Not ready", why)

    _declare_problem_schema(app)

    @app.get("/metrics", response_class=PlainTextResponse, responses=problems(*auth))
    def metrics() -> Response:
        return Response(render_metrics(core), media_type="text/plain; version=0.0.4")

    return app
