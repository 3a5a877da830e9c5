"""The IMCopilot skill registry (DESIGN §7): one entry per skill, read by every floor.

A new skill is its entry here, its reward terms (``sim/envs``) and its checkpoint. The gateway validates names
against :data:`SKILL_NAMES` (or what a server's ``ListSkills`` reports); training, evaluation and the sim read
the rest.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from services.common import embodiment as emb
from services.common.names import lookup


@dataclass(frozen=True)
class SkillSpec:
    """What defines an in-hand skill, independent of any checkpoint.

    Attributes:
        name: the wire name (``Control``/``Act`` ``skill``).
        axes: target axes a caller may ask for; an axis-agnostic skill ignores the axis.
        axis_agnostic: the axis is not a policy input (``hold``).
        reward_overrides: reward scales on top of the sim preset's (``InHandRewards`` field -> scale).
        success: ``rotation`` (turned >= ``success_rad`` about the axis, no drop) or ``no_drop``.
        success_rad: rotation a ``rotation`` success needs.
        description: one line for listings.
    """

    name: str
    axes: tuple[str, ...] = tuple(emb.ROTATION_AXES)
    axis_agnostic: bool = False
    reward_overrides: Mapping[str, float] = field(default_factory=dict)
    success: str = "no_drop"
    success_rad: float = 2 * math.pi
    description: str = ""

    def sim_preset(self, axis: str) -> str:
        """The in-hand sim preset (``sim/envs/config.py``) for this skill about ``axis``."""
        return self.name if self.axis_agnostic else f"{self.name}_{axis}"

    @property
    def sim_presets(self) -> tuple[str, ...]:
        """Every preset training samples by default: one per axis, or the one axis-agnostic preset."""
        return (self.name,) if self.axis_agnostic else tuple(self.sim_preset(a) for a in self.axes)

    @property
    def success_text(self) -> str:
        """The success rule in words (recorded beside evaluation figures)."""
        if self.success == "rotation":
            return "rotation >= 2*pi about the axis within the horizon, no drop"
        return "no drop within the horizon"

    def succeeded(self, rotation_rad: float, dropped: bool) -> bool:
        """The success rule on one trial's best rotation about the axis and whether the object fell."""
        if dropped:
            return False
        return self.success != "rotation" or rotation_rad >= self.success_rad


SKILLS: Mapping[str, SkillSpec] = MappingProxyType(
    {
        "rotate": SkillSpec(
            "rotate",
            axes=("z+", "z-"),
            # The integrated action turns exploration noise into a random walk of the targets, so the sim's default
            # pose_diff (−0.1·‖q − q_grasp‖², ≈ −0.27/step after 10 s of σ = 0.6 noise) outweighs the clipped
            # rotation reward (≤ 0.5/step) and PPO learns to freeze; even −0.02 still dominated the advantages.
            # rot ×2 (≤ 1/step) makes turning the main signal; a drop (−10) still costs 10 steps of turning.
            reward_overrides={"rot": 2.0, "pose_diff": -0.01},
            success="rotation",
            description="rotate the object in hand about an axis (z+ counter-clockwise, z- clockwise from above)",
        ),
        "hold": SkillSpec(
            "hold",
            axes=("z+", "z-"),
            axis_agnostic=True,
            success="no_drop",
            description="keep the object in hand against perturbations",
        ),
    }
)
"""Every skill, by name."""

SKILL_NAMES: tuple[str, ...] = tuple(SKILLS)
DEFAULT_SKILL = "hold"
"""The skill a pedal or a task gets when it names none."""
DEFAULT_AXIS = "z+"
TRAINED_SIDE = "right"
"""The hand every shipped skill was trained on (the in-hand stand, ``sim/scenes/inhand.py``); the copilot
serves the other hand through the mirror (``services/common/mirror.py``)."""
TRAINED_SKILL = "rotate"
"""The skill ``dexmode train copilot`` and ``dexmode eval copilot`` take when none is named."""


def skill_spec(name: str) -> SkillSpec:
    """Look a skill up; a typo gets the closest names (:class:`~services.common.names.UnknownNameError`)."""
    return lookup(SKILLS, name, "skill")
