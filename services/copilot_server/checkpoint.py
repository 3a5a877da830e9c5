"""Shipped skill checkpoints (DESIGN §7): safetensors weights + ``config.json`` + ``eval.json`` per skill.

Layout::

    checkpoints/<skill>/config.json          # ObsSpec, control rate, λ, joint limits, nets, training record
    checkpoints/<skill>/student.safetensors  # the policy that serves (no privileged input)
    checkpoints/<skill>/teacher.safetensors  # the privileged teacher (evaluation only)
    checkpoints/<skill>/eval.json            # the Table-I analog numbers for this checkpoint

A skill may also ship as per-object experts behind a router (``experts.py``): the same files, with the experts'
weights under ``experts.<i>.`` and ``config.experts`` naming them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

from services.common import embodiment as emb

CHECKPOINT_ROOT = Path(__file__).resolve().parent / "checkpoints"
"""The shipped skills (read-only at run time: trainers and evaluations write here only when told to)."""
OUTPUT_ROOT = Path("out") / "copilot" / "checkpoints"
"""Where trainers export by default (cwd-relative)."""

AXES: Final = emb.ROTATION_AXES
"""Rotation axes by name (the contract's, ``services.common.embodiment.ROTATION_AXES``)."""


@dataclass(frozen=True)
class ObsSpec:
    """How one actor observation is assembled from ``HandObservation`` values (mirrors ``sim/envs/inhand.py``).

    ``[h_t ‖ h_{t−1} ‖ … (history, newest first) ‖ forces ‖ axis]`` with ``h = [q̂ ‖ q̂_target]``,
    ``q̂ = 2(q − lower)/(upper − lower) − 1`` per joint, ``forces`` the 5 fingertip forces (the first 3 of each
    6-axis wrench) ``/ force_scale`` clipped to ``±force_clip``, and the target-axis unit vector.
    A new stream fills its history with its first step.
    """

    history: int = 3
    hand_dof: int = 22
    fingers: int = 5
    force_scale: float = 5.0
    force_clip: float = 3.0
    axis_dim: int = 3
    newest_first: bool = True

    @property
    def step_dim(self) -> int:
        return 2 * self.hand_dof

    @property
    def tactile_dim(self) -> int:
        return 6 * self.fingers

    @property
    def obs_dim(self) -> int:
        return self.history * self.step_dim + 3 * self.fingers + self.axis_dim


@dataclass(frozen=True)
class SkillConfig:
    """Everything the server needs to run a skill, with no torch and no MuJoCo at load time."""

    skill: str
    axes: tuple[str, ...]
    control_hz: float
    action_scale: float
    joint_lower: tuple[float, ...]
    joint_upper: tuple[float, ...]
    obs: ObsSpec = field(default_factory=ObsSpec)
    latent_dim: int = 8
    priv_dim: int = 0
    head_hidden: tuple[int, ...] = (256, 128)
    adapt_hidden: tuple[int, ...] = (256, 128)
    encoder_hidden: tuple[int, ...] = (64, 32)
    checkpoint_id: str = ""
    axis_agnostic: bool = False
    """The skill ignores the commanded axis (``hold``): any known axis name, ``""`` or ``none`` is accepted and the
    observation carries the axis it was trained with (``axes[0]``)."""
    experts: tuple[str, ...] = ()
    """Per-object experts behind a router, in router order (``experts.py``); empty for a single policy."""
    router_hidden: tuple[int, ...] = ()
    router_decay: float = 0.95
    """Per-stream routing evidence decays by this per step (``ExpertMixture.evidence``)."""
    training: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SkillConfig:
        d = dict(data)
        d["obs"] = ObsSpec(**d.get("obs", {}))
        for key in (
            "axes",
            "joint_lower",
            "joint_upper",
            "head_hidden",
            "adapt_hidden",
            "encoder_hidden",
            "experts",
            "router_hidden",
        ):
            if key in d:
                d[key] = tuple(d[key])
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


def skill_dir(skill: str, root: Path | None = None) -> Path:
    return (root or CHECKPOINT_ROOT) / skill


def load_config(skill: str, root: Path | None = None) -> SkillConfig:
    path = skill_dir(skill, root) / "config.json"
    return SkillConfig.from_json(json.loads(path.read_text()))


def available_skills(root: Path | None = None) -> list[str]:
    base = root or CHECKPOINT_ROOT
    if not base.is_dir():
        return []
    return sorted(
        p.name for p in base.iterdir() if (p / "config.json").is_file() and (p / "student.safetensors").is_file()
    )


def file_digest(path: Path) -> str:
    """First 12 hex digits of the file's sha256: the checkpoint id's content part."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]
