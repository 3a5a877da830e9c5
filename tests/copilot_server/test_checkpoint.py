"""The shipped checkpoints: they load, declare what the server needs, and the rotate student turns a ball."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from services.copilot_server.checkpoint import CHECKPOINT_ROOT, available_skills, load_config
from services.copilot_server.experts import load_student_policy as load_student

SHIPPED = available_skills()


@pytest.mark.parametrize("skill", ["rotate", "hold"])
def test_shipped_checkpoint_loads_with_config_and_eval(skill: str) -> None:
    assert skill in SHIPPED, f"no shipped checkpoint for {skill} under {CHECKPOINT_ROOT}"
    cfg = load_config(skill)
    policy, _ = load_student(skill)
    assert cfg.control_hz == 20.0 and cfg.obs.history == 3 and cfg.latent_dim == 8
    assert len(cfg.joint_lower) == len(cfg.joint_upper) == 22
    out = policy(torch.zeros(1, cfg.obs.obs_dim))
    assert out.shape == (1, 22) and torch.isfinite(out).all()
    assert cfg.training.get("command", "").startswith("dexmode train copilot")
    assert cfg.training.get("wall_s", 0) > 0
    evaluation = json.loads((CHECKPOINT_ROOT / skill / "eval.json").read_text())
    assert {"policy", "baseline"} <= set(evaluation)
    assert {"pingpong", "tennis", "apple"} <= set(evaluation["policy"])


def test_student_turns_the_tennis_ball_half_a_turn_in_10s() -> None:
    """Deterministic: nominal tennis ball, fixed seed, the student's mean action, 10 s at 20 Hz."""
    from services.copilot_server.training.envs import sim_config
    from sim.envs.config import NO_RANDOMIZATION
    from sim.envs.inhand import InHandVecEnv

    torch.manual_seed(0)
    policy, cfg = load_student("rotate")
    env = InHandVecEnv(sim_config("rotate", "tennis", "rotate_z+", 1, 1, seed=7, dr=NO_RANDOMIZATION))
    obs = env.reset(seed=7)
    best = 0.0
    for _ in range(round(10 * cfg.control_hz)):
        with torch.inference_mode():
            a = policy(torch.from_numpy(obs["policy"])).numpy()
        obs, _, dropped, _, _ = env.step(a)
        assert not dropped[0], f"dropped the ball after turning {best:.2f} rad"
        best = max(best, float(env.rotation[0]))
    env.close()
    assert best >= math.pi, f"turned {best:.2f} rad (< π) in 10 s"
    assert np.isfinite(best)
