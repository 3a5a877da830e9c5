"""The served observation equals the sim's, and the served integration equals the sim's (real MuJoCo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from services.common.skills import SKILL_NAMES, skill_spec
from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine
from services.copilot_server.training.envs import make_env, obs_spec_of, sim_config
from tests.copilot_server.conftest import write_checkpoint


def _sim_env(axis: str = "z-", n: int = 3):  # type: ignore[no-untyped-def]
    from sim.envs.inhand import InHandVecEnv

    return InHandVecEnv(sim_config("rotate", "tennis", f"rotate_{axis}", n, 1, seed=5))


def test_engine_observation_matches_sim_policy_group(tmp_path: Path) -> None:
    env = _sim_env()
    cfg = write_checkpoint(tmp_path)
    # serve with the sim's joint ranges and observation spec, as the trainer exports them
    import dataclasses
    import json

    cfg = dataclasses.replace(
        cfg, joint_lower=tuple(env.q_lo.tolist()), joint_upper=tuple(env.q_hi.tolist()), obs=obs_spec_of(env)
    )
    (tmp_path / "rotate" / "config.json").write_text(json.dumps(cfg.to_json()))
    engine = CopilotEngine.from_checkpoints(tmp_path)
    streams = [engine.open_stream() for _ in range(env.num_envs)]
    obs = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for k in range(6):
        for i, stream in enumerate(streams):
            ho = HandObservation("right", env.q[i], env.targets[i], env.tips[i], skill="rotate", axis="z-", step=k)
            _, served = engine.observe(stream, ho)
            np.testing.assert_allclose(served, obs["policy"][i], atol=1e-5, err_msg=f"env {i} step {k}")
        obs, *_ = env.step(rng.uniform(-1, 1, (env.num_envs, 22)))
    env.close()


def test_engine_integration_matches_sim(tmp_path: Path) -> None:
    env = _sim_env("z+", 2)
    env.reset(seed=1)
    write_checkpoint(tmp_path, action_scale=env.cfg.action_scale)
    skill = CopilotEngine.from_checkpoints(tmp_path).skills["rotate"]
    skill.lower, skill.upper = env.q_lo.astype(np.float32), env.q_hi.astype(np.float32)
    delta = np.random.default_rng(2).uniform(-1, 1, (2, 22))
    before = env.targets.copy()
    env.step(delta)
    for i in range(2):
        np.testing.assert_allclose(skill.integrate(before[i], delta[i]), env.targets[i], atol=1e-6)
    env.close()


def test_multi_object_vecenv_speaks_rsl_rl() -> None:
    env, spec = make_env("rotate", "pingpong,apple", 8, 1, seed=0)
    obs = env.get_observations()
    assert obs["policy"].shape == (8, spec.obs.obs_dim) and obs["privileged"].shape == (8, spec.priv_dim) == (8, 19)
    assert spec.axes == ("z+", "z-") and spec.objects == ("pingpong", "apple")
    obs, rew, dones, extras = env.step(torch.zeros(8, 22))
    assert rew.shape == dones.shape == extras["time_outs"].shape == (8,)
    env.close()


def test_a_repeated_preset_gets_more_of_the_batch_and_an_unknown_one_is_refused() -> None:
    env, spec = make_env("rotate", "pingpong", 6, 1, 0, presets="rotate_z+,rotate_z-,rotate_z-")
    assert [e.cfg.axis for e in env.envs] == ["z+", "z-", "z-"] and spec.axes == ("z+", "z-")
    env.close()
    with pytest.raises(ValueError, match="not 'rotate' presets"):
        make_env("rotate", "pingpong", 6, 1, 0, presets="hold")


@pytest.mark.parametrize("skill", SKILL_NAMES)
def test_each_skill_trains_on_its_registered_presets_with_its_reward_overrides(skill: str) -> None:
    spec = skill_spec(skill)
    for preset in spec.sim_presets:
        cfg = sim_config(skill, "apple", preset, 2, 1, seed=0)
        assert cfg.task == skill and (cfg.obj, cfg.num_envs) == ("apple", 2)
        for term, scale in spec.reward_overrides.items():
            assert getattr(cfg.rewards, term) == scale, term
