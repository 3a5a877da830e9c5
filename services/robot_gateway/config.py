"""Gateway and episode configuration: frozen dataclasses, a task registry, env-var parsing."""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass, field, fields, replace
from typing import Any

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.robot_gateway.arbiter import MODES

SKILLS = ("hold", "rotate")


@dataclass(frozen=True)
class TaskSpec:
    """What a task implies for the gateway: its scene and which hand the VLA trigger hands to the copilot."""

    scene: str = "tabletop"
    copilot_hand: str | None = "right"
    skill: str = "hold"
    axis: str = "z+"
    success: str | None = None
    """``lift``: an object rose >= 5 cm; ``rotate``: turned >= 2π without a drop; None: not judged."""

    def judge(self, metrics: dict[str, float]) -> bool | None:
        """Success from the backend's task metrics; None when the task or the backend cannot tell."""
        if self.success == "lift" and "max_object_lift_m" in metrics:
            return metrics["max_object_lift_m"] >= 0.05
        if self.success == "rotate" and "rotation_rad" in metrics:
            return abs(metrics["rotation_rad"]) >= 2 * 3.141592653589793 and not metrics.get("dropped", 0.0)
        return None


TASKS: dict[str, TaskSpec] = {
    "tabletop_pick": TaskSpec("tabletop", "right", "hold", "z+", "lift"),
    "tabletop_pick_left": TaskSpec("tabletop", "left", "hold", "z+", "lift"),
    "tabletop_rotate": TaskSpec("tabletop", "right", "rotate", "z+", None),
    "inhand_rotate": TaskSpec("inhand/tennis", "right", "rotate", "z+", "rotate"),
    "idle": TaskSpec("tabletop", None, "hold", "z+", None),
}
"""Named tasks; an episode names one and may override its copilot options."""


def task_spec(name: str) -> TaskSpec:
    """Look a task up; a typo gets the closest names."""
    if name not in TASKS:
        close = difflib.get_close_matches(name, list(TASKS), n=3)
        raise ValidationError("task", f"unknown task {name!r}; did you mean {close}? (known: {sorted(TASKS)})")
    return TASKS[name]


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode as POSTed to ``/v1/episodes`` (DESIGN §4), validated on construction.

    Attributes:
        task: a name in :data:`TASKS`.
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

    def __post_init__(self) -> None:
        spec = task_spec(self.task)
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
        if self.skill not in SKILLS:
            raise ValidationError("skill", f"expected one of {list(SKILLS)}, got {self.skill!r}")

    @property
    def needs_vla(self) -> bool:
        return self.mode in ("autonomous", "shared")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class GatewayConfig:
    """How one gateway runs; every field has an env var ``DEXMODE_ROBOT_<FIELD>`` (see README).

    Attributes:
        robot_id: names the robot in metrics, logs and VLA requests.
        backend / scene / backend_options: which backend to build (registry name) and with what.
        clock: ``realtime`` | ``lockstep`` (mujoco); hardware always runs in wall time.
        control_hz: loop rate.
        vla_target / copilot_target: gRPC targets (``dns:///host:port`` for round-robin).
        vla_deadline_s: per-request deadline.
        image_hz / log_cameras / log_image_size: camera frames written to the episode log.
        copilot_hz: copilot observation rate when the server does not declare one.
        copilot_stale_s: a copilot target older than this is not used (hold).
        teleop_timeout_s: operator targets older than this are not used (hold).
        max_delta: per-tick joint delta limit (rad).
        lockstep_latency_ticks: in lockstep, a fixed chunk latency (ticks) instead of the measured one.
        driver_address / driver_spawn: hardware driver socket, and the robot of a spawned reference driver.
        redis_url: episode log Redis (empty: ``REDIS_URL``, else an embedded server).
    """

    robot_id: str = "robot0"
    backend: str = "mujoco"
    scene: str = "tabletop"
    backend_options: dict[str, Any] = field(default_factory=dict)
    clock: str = "realtime"
    control_hz: float = float(emb.CONTROL_HZ)
    vla_target: str = "dns:///127.0.0.1:50051"
    copilot_target: str = "dns:///127.0.0.1:50061"
    vla_deadline_s: float = 2.0
    image_hz: float = float(emb.DATASET_IMAGE_HZ)
    log_cameras: tuple[str, ...] = ("head_left",)
    log_image_size: int = 224
    copilot_hz: float = 20.0
    copilot_stale_s: float = 0.25
    teleop_timeout_s: float = 0.25
    max_delta: float = 0.05
    lockstep_latency_ticks: int | None = None
    driver_address: str = ""
    driver_spawn: str = ""
    redis_url: str = ""

    def backend_kwargs(self) -> dict[str, Any]:
        """Keyword options for the registered backend, from this config."""
        opts: dict[str, Any] = {"control_hz": self.control_hz}
        if self.backend == "mujoco":
            opts.update(scene=self.scene, clock=self.clock, lockstep_latency_ticks=self.lockstep_latency_ticks)
        elif self.backend == "hardware":
            opts.update(address=self.driver_address, spawn=self.driver_spawn or None, scene=self.scene)
        elif self.backend == "null":
            opts.update(clock=self.clock, max_delta=self.max_delta)
        return {**opts, **self.backend_options}

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, **overrides: Any) -> GatewayConfig:
        """Defaults, then ``DEXMODE_ROBOT_*`` variables, then explicit overrides (CLI flags)."""
        env = dict(os.environ if env is None else env)
        values: dict[str, Any] = {}
        for f in fields(cls):
            raw = env.get(f"DEXMODE_ROBOT_{f.name.upper()}")
            if raw is None or f.name == "backend_options":
                continue
            values[f.name] = _parse(f.name, raw, getattr(cls(), f.name))
        cfg = replace(cls(), **values)
        return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def _parse(name: str, raw: str, default: Any) -> Any:
    try:
        if isinstance(default, bool):
            return raw.lower() in ("1", "true", "yes", "on")
        if isinstance(default, float):
            return float(raw)
        if isinstance(default, int) or (default is None and name.endswith("ticks")):
            return int(raw)
        if isinstance(default, tuple):
            return tuple(x.strip() for x in raw.split(",") if x.strip())
    except ValueError:
        raise ValidationError(f"DEXMODE_ROBOT_{name.upper()}", f"cannot parse {raw!r}") from None
    return raw
