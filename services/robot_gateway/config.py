"""Gateway and episode configuration: frozen values; the gateway's settings from flags, env and ``.env``.

Tasks and skills are the common registries' (``services.common.tasks``, ``services.common.skills``); a backend's
own options are its own (``services.robot_gateway.backends.options``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Annotated, Any

import pydantic
from pydantic_settings import NoDecode, SettingsConfigDict

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.names import check_name
from services.common.settings import EmptyIsNone, Settings
from services.common.skills import SKILL_NAMES
from services.common.tasks import task_info
from services.robot_gateway.arbiter import MODES


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode as POSTed to ``/v1/episodes`` (DESIGN §4), validated on construction.

    Attributes:
        task: a name in ``services.common.tasks.TASKS``.
        instruction: the language prompt for the VLA.
        mode: ``autonomous`` | ``teleop`` | ``shared``.
        seed: backend reset seed (and VLA sampling seed base).
        max_steps: ticks to run; the episode completes after them.
        copilot_hand / skill / axis: override the task's copilot configuration.
        chunk_threshold: request the next chunk when fewer actions remain.
        temporal_ensemble: average overlapping chunks.
        trigger_release_ticks: ticks in a row with ``c <= 0.5`` before an engaged copilot hand goes back
            to the VLA (engaging stays immediate at ``c > 0.5``).
        num_steps: Euler steps for the VLA sampler (0 = server default).
        real_time_chunking: send each request with the unexecuted tail of the current chunk and the expected
            delay, so the next chunk continues the motion instead of jumping (DESIGN §3).
        cameras / image_hz: the cameras logged and their rate for this episode (None: the gateway's
            ``log_cameras`` / ``image_hz``); a collection episode logs the VLA cameras at the control rate.
            The rate must not exceed the gateway's control rate (checked when the episode is created).
    """

    task: str
    instruction: str = ""
    mode: str = "autonomous"
    seed: int = 0
    max_steps: int = 500
    copilot_hand: str | None = None
    skill: str | None = None
    axis: str | None = None
    chunk_threshold: int = 25
    temporal_ensemble: bool = False
    trigger_release_ticks: int = 10
    num_steps: int = 0
    real_time_chunking: bool = False
    cameras: tuple[str, ...] | None = None
    image_hz: float | None = None

    def __post_init__(self) -> None:
        spec = task_info(self.task)
        if self.cameras is not None:
            object.__setattr__(self, "cameras", tuple(check_name(c, emb.CAMERAS, "camera") for c in self.cameras))
        if self.image_hz is not None and not self.image_hz > 0:  # the control-rate bound: the core knows the rate
            raise ValidationError("image_hz", f"must be > 0, got {self.image_hz:g}")
        if self.mode not in MODES:
            raise ValidationError("mode", f"expected one of {list(MODES)}, got {self.mode!r}")
        if not 1 <= self.max_steps <= 10_000_000:
            raise ValidationError("max_steps", "must be in [1, 10000000]")
        if self.seed < 0:
            raise ValidationError("seed", "must be >= 0")
        if not 1 <= self.chunk_threshold <= 10_000:
            raise ValidationError("chunk_threshold", "must be in [1, 10000]")
        if not 1 <= self.trigger_release_ticks <= 10_000:
            raise ValidationError("trigger_release_ticks", "must be in [1, 10000]")
        object.__setattr__(self, "copilot_hand", self.copilot_hand or spec.copilot_hand)
        object.__setattr__(self, "skill", self.skill or spec.skill)
        object.__setattr__(self, "axis", self.axis or spec.axis)
        if self.copilot_hand is not None and self.copilot_hand not in emb.SIDES:
            raise ValidationError("copilot_hand", f"expected one of {list(emb.SIDES)}, got {self.copilot_hand!r}")
        if self.needs_vla and not self.instruction.strip():
            raise ValidationError("instruction", f"a {self.mode} episode needs an instruction for the VLA")
        check_name(str(self.skill), SKILL_NAMES, "skill")

    @property
    def needs_vla(self) -> bool:
        return self.mode in ("autonomous", "shared")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class GatewayConfig(Settings):
    """How one gateway runs: flags (keywords), then ``DEXMODE_ROBOT_<FIELD>`` variables, then ``.env``, then defaults.

    Attributes:
        robot_id: names the robot in metrics, logs and VLA requests.
        backend: registry name of the backend; its options are its own (``DEXMODE_ROBOT_<BACKEND>_*``).
        control_hz: loop rate.
        vla_target / copilot_target: gRPC targets (``dns:///host:port`` for round-robin).
        vla_deadline_s: per-request deadline.
        image_hz / log_cameras / log_image_size: camera frames written to the episode log (an episode may
            override the cameras and the rate).
        feedback_cameras / feedback_hz / feedback_image_size: the operator's frames (the stereo head), rendered
            while a Teleop stream is open and sent in its feedback; ``feedback_hz`` 0 sends none.
        copilot_hz: copilot observation rate when the server does not declare one.
        copilot_stale_s: a copilot target older than this is not used (hold).
        teleop_timeout_s: operator targets older than this are not used (hold): DESIGN §12's 100 ms of silence.
        lockstep_teleop_wait_s: in lockstep, a teleop or shared tick first waits this long (wall seconds) for an
            operator command newer than the last one it used, then holds; so an operator answering each
            feedback with one command drives the sim one tick per command.
        lockstep_latency_ticks: in lockstep, a fixed chunk latency (ticks) instead of the measured one.
        redis_url: episode log Redis (empty: ``REDIS_URL``, else the embedded store).
        token: when set (``DEXMODE_ROBOT_TOKEN``), REST (but the probes) and Teleop need ``Bearer <token>``.
    """

    model_config = SettingsConfigDict(env_prefix="DEXMODE_ROBOT_", extra="ignore")  # frozen, .env: from Settings

    robot_id: str = "robot0"
    backend: str = "mujoco"
    control_hz: float = pydantic.Field(float(emb.CONTROL_HZ), gt=0)
    vla_target: str = "dns:///127.0.0.1:50051"
    copilot_target: str = "dns:///127.0.0.1:50061"
    vla_deadline_s: float = 2.0
    image_hz: float = float(emb.DATASET_IMAGE_HZ)
    log_cameras: Annotated[tuple[str, ...], NoDecode] = ("head_left",)
    log_image_size: int = 224
    feedback_cameras: Annotated[tuple[str, ...], NoDecode] = ("head_left", "head_right")
    feedback_hz: float = pydantic.Field(25.0, ge=0)
    feedback_image_size: int = pydantic.Field(224, gt=0)
    copilot_hz: float = 20.0
    copilot_stale_s: float = 0.25
    teleop_timeout_s: float = 0.1
    lockstep_teleop_wait_s: float = pydantic.Field(2.0, ge=0)
    lockstep_latency_ticks: int | None = None
    redis_url: str = ""
    token: Annotated[str | None, EmptyIsNone] = pydantic.Field(default=None, repr=False)

    @pydantic.field_validator("log_cameras", "feedback_cameras", mode="before")
    @classmethod
    def _comma_list(cls, value: Any) -> Any:
        if isinstance(value, str):  # DEXMODE_ROBOT_LOG_CAMERAS=head_left,wrist_right
            return tuple(x.strip() for x in value.split(",") if x.strip())
        return value

    @pydantic.field_validator("feedback_cameras")
    @classmethod
    def _known_cameras(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [c for c in value if c not in emb.CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera {unknown[0]!r}; expected some of {list(emb.CAMERAS)}")
        return value
