"""The REST API's response bodies (DESIGN §4), as the OpenAPI document declares them.

Every route answers one of these models, or an RFC 7807 problem (``application/problem+json``) for the statuses
declared beside it.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

PROBLEM = "application/problem+json"


class Problem(BaseModel):
    """An RFC 7807 problem: what went wrong, in one line (``detail``)."""

    type: str
    title: str
    status: int
    detail: str
    errors: list[dict[str, Any]] | None = Field(default=None, description="per-field errors of a 422")


class EpisodeView(BaseModel):
    """One episode: status, step, task success and metrics, copilot engagement, its spec, loop metrics."""

    id: str
    status: str = Field(description="pending | running | completed | stopped | failed | estopped")
    reason: str
    step: int
    success: bool | None = Field(description="the task's rule on its metrics; null when it cannot tell")
    task: dict[str, float] = Field(description="named task metrics (sim: max_object_lift_m, gears_seated, ...)")
    copilot: dict[str, Any]
    spec: dict[str, Any]
    metrics: dict[str, Any]
    events: list[dict[str, Any]] | None = Field(default=None, description="the latest events (GET only)")


class EpisodeRow(BaseModel):
    id: str
    status: str
    step: int
    task: str
    mode: str


class EpisodeList(BaseModel):
    episodes: list[EpisodeRow]


class EstopState(BaseModel):
    estop: bool


class RobotStateView(BaseModel):
    """The robot: its backend's facts, e-stop, the running episode, and the newest joint state."""

    model_config = ConfigDict(extra="allow")  # a backend adds its own facts (scene, substeps, driver hello)
    robot_id: str
    estop: bool
    backend: str
    clock: str
    control_hz: float
    episode: str | None
    connected: bool
    scene: str | None = Field(default=None, description="the sim scene the robot serves (sim and reference drivers)")
    time: float | None = None
    qpos: list[float] | None = None
    qvel: list[float] | None = None
    force: list[float] | None = None
    tactile: list[float] | None = None


class RobotLimits(BaseModel):
    """The robot's joint limits, per embodiment joint (63, in ``services.common.embodiment.JOINT_NAMES`` order)."""

    joints: list[str]
    lower: list[float] = Field(description="position lower limits (rad)")
    upper: list[float] = Field(description="position upper limits (rad)")
    max_delta: list[float] = Field(description="the most a joint target moves in one control tick (rad)")


class Status(BaseModel):
    status: str


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route: each status answered as a :class:`Problem` in ``application/problem+json``."""
    text = {400: "a body that is not JSON text", 401: "missing or wrong bearer token", 404: "no such episode",
            409: "conflicts with the robot's state", 422: "invalid request", 503: "not ready"}  # fmt: skip
    schema = {"$ref": "#/components/schemas/Problem"}
    return {s: {"description": text.get(s, "problem"), "content": {PROBLEM: {"schema": schema}}} for s in statuses}
