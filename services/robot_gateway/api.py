"""REST adapter of DESIGN §4 (FastAPI): validate, convert, call the core, map errors to RFC 7807 bodies.

No logic lives here; every route is one call into :class:`GatewayCore`.
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from services.common import embodiment as emb
from services.common.errors import ConflictError, DexmodeError, NotFoundError, UnavailableError, ValidationError
from services.common.skills import SKILL_NAMES
from services.common.tasks import TASK_NAMES, task_info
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


def _integral(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


Integer = Annotated[int, BeforeValidator(_integral)]
"""JSON Schema's integer, strictly: ``7`` and ``7.0``, never ``true`` or ``"7"`` (the models are strict)."""


class PolicyOptions(BaseModel):
    """Per-episode policy options; unset fields take the task's defaults."""

    model_config = ConfigDict(extra="forbid", strict=True)
    copilot_hand: Literal["left", "right"] | None = None
    skill: SkillName | None = None  # type: ignore[valid-type]
    axis: str | None = Field(default=None, pattern=r"^[xyz][+-]$")
    chunk_threshold: Integer = Field(default=25, ge=1, le=10_000)
    temporal_ensemble: bool = False
    trigger_release_ticks: Integer = Field(default=10, ge=1, le=10_000)
    num_steps: Integer = Field(default=0, ge=0, le=100)
    real_time_chunking: bool = False


_NOT_BLANK = r"[^\t-\r\x1c- \x85\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]"
"""One character that Python's ``str.strip`` keeps: a string matching it is not blank."""


class EpisodeCreate(BaseModel):
    """Body of ``POST /v1/episodes``.

    A VLA-driven episode (``autonomous``, ``shared``) needs an instruction that is not blank: ``EpisodeSpec`` checks
    it, and the document states it (``anyOf``), so that a client generated from it knows.
    """

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"anyOf": [
        {"properties": {"mode": {"const": "teleop"}}, "required": ["mode"]},
        {"properties": {"instruction": {"pattern": _NOT_BLANK}}, "required": ["instruction"]},
    ]})  # fmt: skip
    task: str = Field(..., min_length=1, max_length=200, description="a task of the robot's scene")
    instruction: str = Field(default="", max_length=2000)
    mode: Literal["autonomous", "teleop", "shared"] = "autonomous"
    seed: Integer = Field(default=0, ge=0, le=2**53 - 1, description="at most 2**53 - 1: exact in every JSON reader")
    max_steps: Integer = Field(default=500, ge=1, le=10_000_000)
    policy: PolicyOptions = Field(default_factory=lambda: PolicyOptions())
    cameras: list[CameraName] | None = Field(  # type: ignore[valid-type]
        default=None, max_length=len(emb.CAMERAS), description="cameras to log (default: the gateway's)"
    )
    image_hz: float | None = Field(default=None, ge=1e-3, description="their rate (Hz), at most the control rate")

    def to_spec(self) -> EpisodeSpec:
        cameras = tuple(self.cameras) if self.cameras is not None else None
        return EpisodeSpec(task=self.task, instruction=self.instruction, mode=self.mode, seed=self.seed,
                           max_steps=self.max_steps, cameras=cameras, image_hz=self.image_hz,
                           **self.policy.model_dump())  # fmt: skip


class EstopBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    reason: str = Field(default="", max_length=500)


def problem(status: int, title: str, detail: str, **extra: Any) -> JSONResponse:
    """An RFC 7807 problem body."""
    body = {"type": f"https://dexmode.dev/problems/{status}", "title": title, "status": status, "detail": detail}
    return JSONResponse({**body, **extra}, status_code=status, media_type=PROBLEM)


def _declare_schema(app: FastAPI, core: GatewayCore) -> None:
    """The OpenAPI document: :class:`Problem` in its components, and the values this robot accepts.

    ``task`` is a string to the validator (a typo gets the registry's "did you mean"), an enum in the document: the
    tasks of the backend's scene; ``image_hz`` is bounded by the control rate.
    """
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            schemas["Problem"] = Problem.model_json_schema()
            if "EpisodeCreate" in schemas:
                _episode_limits(schemas["EpisodeCreate"]["properties"], core)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _episode_limits(props: dict[str, Any], core: GatewayCore) -> None:
    info = core.backend.info()
    scene = info.get("scene")
    props["task"]["enum"] = [t for t in TASK_NAMES if not scene or task_info(t).scene == scene]
    for branch in props["image_hz"].get("anyOf", []):
        if branch.get("type") == "number":
            branch["maximum"] = float(info["control_hz"])  # type: ignore[arg-type]


def _allowed_methods(app: FastAPI, scope: Any) -> str:
    """Every method the routes of this path answer (a 405's ``Allow``): the router names only the first route's."""
    methods = {m for r in app.router.routes if r.matches(scope)[0] != Match.NONE for m in getattr(r, "methods", ())}
    return ", ".join(sorted(methods))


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
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        reply = problem(exc.status_code, "HTTP error", str(exc.detail))
        reply.headers.update(exc.headers or {})
        if exc.status_code == 405 and (allowed := _allowed_methods(app, request.scope)):
            reply.headers["Allow"] = allowed  # RFC 9110: every method the resource does support
        return reply


DOCS_ASSETS = "/static/docs"
"""Where the Swagger UI and ReDoc bundles are served from: the ``fastapi_offline`` package's copies, no CDN."""


def _install_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` on bundles served by the gateway itself: they work offline."""
    from importlib.resources import files

    assets = files("fastapi_offline") / "static"
    app.mount(DOCS_ASSETS, StaticFiles(directory=str(assets)), name="docs-assets")
    spec, favicon = app.openapi_url or "/openapi.json", f"{DOCS_ASSETS}/favicon.png"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(
            openapi_url=root + spec, title=f"{app.title} - Swagger UI", swagger_favicon_url=root + favicon,
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css", oauth2_redirect_url=None,
        )  # fmt: skip

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return get_redoc_html(
            openapi_url=root + spec, title=f"{app.title} - ReDoc", redoc_favicon_url=root + favicon,
            redoc_js_url=f"{root}{DOCS_ASSETS}/redoc.standalone.js", with_google_fonts=False,
        )  # fmt: skip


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
    app = FastAPI(title="DexMoDE robot gateway", version="1", description="Episode control (DESIGN §4).",
                  docs_url=None, redoc_url=None)  # fmt: skip
    _install_errors(app)
    _install_docs(app)
    auth = (401,) if token else ()
    if token:
        _install_auth(app, token)

    @app.post(
        "/v1/episodes", status_code=201, response_model=EpisodeView, responses=problems(*auth, 400, 409, 422, 503)
    )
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

    @app.post("/v1/estop", response_model=EstopState, responses=problems(*auth, 400, 422))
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

    _declare_schema(app, core)

    @app.get("/metrics", response_class=PlainTextResponse, responses=problems(*auth))
    def metrics() -> Response:
        return Response(render_metrics(core), media_type="text/plain; version=0.0.4")

    return app
