"""Shared factories: small real checkpoints written through the same files the trainer exports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from services.copilot_server.checkpoint import ObsSpec, SkillConfig
from services.copilot_server.policy import StudentPolicy

torch.set_num_threads(1)

LOWER = tuple([-0.4] * 22)
UPPER = tuple([1.5] * 22)


def write_checkpoint(
    root: Path,
    skill: str = "rotate",
    axes: tuple[str, ...] = ("z+", "z-"),
    seed: int = 0,
    const_delta: np.ndarray | None = None,
    action_scale: float = 0.05,
) -> SkillConfig:
    """A randomly initialised student (or one whose output is ``const_delta``) with its config.json."""
    torch.manual_seed(seed)
    spec = ObsSpec()
    policy = StudentPolicy(spec.obs_dim, 8, 22, (32, 32), (32, 16))
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(3.0)  # make the output depend visibly on every input step
        if const_delta is not None:
            last = policy.head[-1]
            last.weight.zero_()
            last.bias.copy_(torch.as_tensor(const_delta, dtype=torch.float32))
    cfg = SkillConfig(
        skill=skill,
        axes=axes,
        control_hz=20.0,
        action_scale=action_scale,
        joint_lower=LOWER,
        joint_upper=UPPER,
        obs=spec,
        head_hidden=(32, 32),
        adapt_hidden=(32, 16),
        checkpoint_id=f"{skill}-test{seed}",
    )
    d = root / skill
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(d / "student.safetensors"))
    (d / "config.json").write_text(json.dumps(cfg.to_json()))
    return cfg


@pytest.fixture
def ckpt_root(tmp_path: Path) -> Path:
    write_checkpoint(tmp_path, "rotate", ("z+", "z-"), seed=0)
    write_checkpoint(tmp_path, "hold", ("z+", "z-"), seed=1)
    return tmp_path
