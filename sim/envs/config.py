"""Frozen configs of the in-hand RL environment and a named preset registry (DESIGN §7)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Final

from services.common.names import check_name, lookup
from services.common.skills import SKILL_NAMES


@dataclass(frozen=True)
class DomainRandConfig:
    """Per-episode randomization ranges (uniform); set a range to (1, 1) / 0 to switch it off.

    Attributes:
        scale: object scale factor (geometry; mass is randomized separately).
        mass: object mass multiplier.
        friction: object sliding-friction multiplier.
        com: max CoM offset per axis, m (capped per object by ``ObjectSpec.com_max``).
        gravity: gravity magnitude, m/s².
        gravity_tilt: max tilt of the gravity vector from −z, rad.
        kp: hand PD stiffness multiplier (per joint).
        kv: hand PD damping multiplier (per joint).
    """

    scale: tuple[float, float] = (0.9, 1.1)
    mass: tuple[float, float] = (0.7, 1.3)
    friction: tuple[float, float] = (0.6, 1.3)
    com: float = 0.005
    gravity: tuple[float, float] = (9.6, 10.0)
    gravity_tilt: float = 0.05
    kp: tuple[float, float] = (0.8, 1.2)
    kv: tuple[float, float] = (0.8, 1.2)


NO_RANDOMIZATION: Final = DomainRandConfig(
    scale=(1.0, 1.0),
    mass=(1.0, 1.0),
    friction=(1.0, 1.0),
    com=0.0,
    gravity=(9.81, 9.81),
    gravity_tilt=0.0,
    kp=(1.0, 1.0),
    kv=(1.0, 1.0),
)


@dataclass(frozen=True)
class RewardScales:
    """Scale of each named reward term (``_reward_*`` positive, ``_cost_*`` given a negative scale).

    The per-step reward is ``Σ scale · term``; each term is also summed per episode in extras.
    """

    rot: float = 1.0
    """``_reward_rot``: angular velocity about the target axis (rad/s), clipped to ±rot_clip."""
    still: float = 0.0
    """``_reward_still``: exp(−|v|/0.02 − |ω|/0.5), for the hold task."""
    grasp: float = 0.0
    """``_reward_grasp``: fraction of the 5 fingertips pressing the object (|f| > 0.3 N), for hold."""
    linvel: float = -0.3
    """``_cost_linvel``: ‖v_object‖₁ (m/s)."""
    work: float = -0.05
    """``_cost_work``: Σ|τ·q̇| over the hand joints (W)."""
    torque: float = -0.1
    """``_cost_torque``: ‖τ‖² over the hand joints (N²·m²)."""
    pose_diff: float = -0.01
    """``_cost_pose_diff``: ‖q − q_grasp‖² (rad²) from the episode's initial grasp."""
    drop: float = -10.0
    """``_cost_drop``: 1 on the step the object leaves the hand (the episode then terminates)."""


HOLD_REWARDS: Final = RewardScales(rot=0.0, still=1.0, grasp=0.2, linvel=-0.3, work=-0.05, torque=-0.1, pose_diff=-0.1)


@dataclass(frozen=True)
class PerturbConfig:
    """Random external wrenches on the object (``xfrc_applied``), redrawn every ``interval_s``.

    Force magnitude is uniform in [0, force·m·g] N, torque magnitude in [0, torque·m·g·r] N·m
    (r the object radius), each in a random direction, active with probability ``prob``.
    """

    force: float = 0.0
    torque: float = 0.0
    interval_s: float = 0.5
    prob: float = 0.5


@dataclass(frozen=True)
class InHandConfig:
    """The in-hand environment.

    Attributes:
        obj: object name (``pingpong``, ``tennis``, ``apple``).
        task: the skill trained here, one of ``services.common.skills.SKILL_NAMES`` (``rotate`` about ``axis``,
            ``hold``); another name is refused with the closest ones.
        axis: target axis name, ``z+`` = counter-clockwise seen from above.
        num_envs: batch size.
        num_threads: worker threads stepping the batch (GIL released in ``mj_step``).
        control_hz: policy rate; ``substeps = 1 / (control_hz · timestep)``.
        timestep: physics step, s (5 ms: see ``sim/README.md``).
        episode_s: episode length before a time-out, s.
        action_scale: λ in ``q_t = q_{t−1} + λ·Δθ`` (rad per step for Δθ = 1).
        rot_clip: clip of the rotation reward, rad/s.
        history: proprioception history length in the observation.
        force_scale: fingertip forces are divided by this (N) and clipped to ±3.
        dr: domain randomization; rewards: term scales; perturb: external wrenches.
        seed: base seed; env ``i`` of a reset with seed ``s`` uses ``(s, i)``.
    """

    obj: str = "tennis"
    task: str = "rotate"
    axis: str = "z+"
    num_envs: int = 64
    num_threads: int = 2
    control_hz: float = 20.0
    timestep: float = 0.005
    episode_s: float = 20.0
    action_scale: float = 1.0 / 24.0
    rot_clip: float = 0.5
    history: int = 3
    force_scale: float = 5.0
    dr: DomainRandConfig = field(default_factory=DomainRandConfig)
    rewards: RewardScales = field(default_factory=RewardScales)
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        check_name(self.task, SKILL_NAMES, "task")

    @property
    def substeps(self) -> int:
        return max(1, round(1.0 / (self.control_hz * self.timestep)))

    @property
    def max_episode_length(self) -> int:
        return round(self.episode_s * self.control_hz)

    def replace(self, **kw: object) -> InHandConfig:
        return dataclasses.replace(self, **kw)  # type: ignore[arg-type]


PRESETS: Final[dict[str, InHandConfig]] = {
    "rotate_z+": InHandConfig(axis="z+"),
    "rotate_z-": InHandConfig(axis="z-"),
    "hold": InHandConfig(
        task="hold", rewards=HOLD_REWARDS, perturb=PerturbConfig(force=0.5, torque=0.5, interval_s=0.5, prob=0.5)
    ),
}
"""Named presets; ``get_config("rotate_z-").replace(obj="apple")`` for a variant."""


def get_config(name: str) -> InHandConfig:
    """A preset by name; a typo gets the closest names in the error (``UnknownNameError``, a ``KeyError``)."""
    return lookup(PRESETS, name, "in-hand preset")
