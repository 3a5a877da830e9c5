"""The batched in-hand RL env: shapes, determinism, reward terms by hand, rsl_rl contract."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.names import UnknownNameError
from services.common.skills import SKILL_NAMES, skill_spec
from sim.envs.config import NO_RANDOMIZATION, InHandConfig, RewardScales, get_config
from sim.envs.inhand import PRIV_DIM, TERMS, InHandVecEnv, obs_dim


@pytest.fixture(scope="module")
def env() -> InHandVecEnv:
    e = InHandVecEnv(InHandConfig(num_envs=4, num_threads=2, episode_s=1.0))
    e.reset(seed=3)
    yield e
    e.close()


def test_observation_and_action_shapes(env: InHandVecEnv) -> None:
    obs = env.observations()
    assert obs["policy"].shape == (4, obs_dim(env.cfg)) == (4, 150)
    assert obs["critic"].shape == (4, 150 + PRIV_DIM)
    assert obs["policy"].dtype == np.float32
    np.testing.assert_allclose(obs["policy"][:, -3:], [[0, 0, 1]] * 4)
    obs, rew, term, trunc, info = env.step(np.zeros((4, 22)))
    assert rew.shape == term.shape == trunc.shape == (4,)
    assert np.isfinite(obs["critic"]).all()


def test_actions_integrate_into_pd_targets(env: InHandVecEnv) -> None:
    env.reset(seed=3)
    t0 = env.targets.copy()
    a = np.zeros((4, 22))
    a[:, 6] = 1.0  # index mcp_fe
    a[:, 7] = 5.0  # clipped to 1
    env.step(a)
    lam = env.cfg.action_scale
    np.testing.assert_allclose(env.targets[:, 6] - t0[:, 6], lam, atol=1e-12)
    np.testing.assert_allclose(env.targets[:, 7] - t0[:, 7], lam, atol=1e-12)
    np.testing.assert_allclose(np.delete(env.targets - t0, [6, 7], axis=1), 0.0, atol=1e-12)


def test_time_out_and_episode_extras(env: InHandVecEnv) -> None:
    env.reset(seed=3)
    ends = []
    for _ in range(env.max_episode_length):
        _, _, term, trunc, info = env.step(np.zeros((4, 22)))
        ends.append(trunc | term)
    assert ends[-1].all() and not np.any(ends[:-1])
    assert set(info["episode"]) >= {f"Episode_Reward/{t}" for t in TERMS} | {"Episode/rotation_rad"}
    assert (env.episode_length_buf == 0).all()


def test_determinism_under_seed_and_thread_count() -> None:
    runs = []
    for threads in (1, 2, 2):
        e = InHandVecEnv(InHandConfig(num_envs=3, num_threads=threads))
        e.reset(seed=11)
        rng = np.random.default_rng(0)
        for _ in range(5):
            obs, *_ = e.step(rng.uniform(-1, 1, (3, 22)))
        runs.append(obs["critic"])
        e.close()
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[1], runs[2])


def test_domain_randomization_reaches_the_models() -> None:
    e = InHandVecEnv(InHandConfig(num_envs=3, num_threads=1))
    e.reset(seed=0)
    b = e.idx.obj_body
    masses = [m.body_mass[b] for m in e.models]
    assert len(set(masses)) == 3
    assert all(0.7 * 0.058 <= x <= 1.3 * 0.058 for x in masses)
    np.testing.assert_allclose(e.dr[:, 0] * 0.058, masses)
    assert len({m.opt.gravity[2] for m in e.models}) == 3
    assert len({float(m.actuator_gainprm[0, 0]) for m in e.models}) == 3
    e.close()


def test_reward_terms_by_hand() -> None:
    e = InHandVecEnv(InHandConfig(num_envs=2, num_threads=1, dr=NO_RANDOMIZATION))
    e.reset(seed=0)
    e.obj_qvel[:] = [[0.1, -0.2, 0.05, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    e.tau[:] = 0.0
    e.tau[0, :2] = [0.5, -0.2]
    e.dq[:] = 0.0
    e.dq[0, :2] = [2.0, 1.0]
    e.q[:] = e.q_grasp
    e.q[1, 3] += 0.1
    e.tips[:] = 0.0
    e.tips[0, 2] = 1.0  # thumb fz
    e.tips[0, 6 + 1] = -0.5  # index fy
    e.tips[1, 12] = 0.2  # middle fx: below the threshold
    t = e.reward_terms(np.array([0.3, -2.0]), np.array([False, True]))
    np.testing.assert_allclose(t["grasp"], [0.4, 0.0])
    np.testing.assert_allclose(t["rot"], [0.3, -0.5])  # clipped at rot_clip
    np.testing.assert_allclose(t["linvel"], [0.35, 0.0])
    np.testing.assert_allclose(t["work"], [0.5 * 2.0 + 0.2 * 1.0, 0.0])
    np.testing.assert_allclose(t["torque"], [0.25 + 0.04, 0.0])
    np.testing.assert_allclose(t["pose_diff"], [0.0, 0.01])
    np.testing.assert_allclose(t["drop"], [0.0, 1.0])
    np.testing.assert_allclose(t["still"], [np.exp(-np.sqrt(0.0525) / 0.02 - 3.0 / 0.5), 1.0])
    e.close()


def test_rotation_reward_sign_follows_the_axis() -> None:
    for axis, sign in (("z+", 1.0), ("z-", -1.0)):
        e = InHandVecEnv(
            InHandConfig(num_envs=1, num_threads=1, axis=axis, dr=NO_RANDOMIZATION, rewards=RewardScales())
        )
        e.reset(seed=0)
        e.prev_quat[:] = [1.0, 0.0, 0.0, 0.0]
        from sim.scenes.inhand import rotation_increment

        inc = rotation_increment(e.prev_quat, np.array([[np.cos(0.01), 0, 0, np.sin(0.01)]]), e.axis)
        assert inc[0] == pytest.approx(sign * 0.02)
        e.close()


def test_hold_preset_applies_wrenches() -> None:
    cfg = get_config("hold").replace(num_envs=8, num_threads=1)
    e = InHandVecEnv(cfg)
    e.reset(seed=0)
    e.step(np.zeros((8, 22)))
    assert np.abs(e.wrench).sum() > 0
    assert cfg.rewards.still > 0 and cfg.rewards.rot == 0
    e.close()


@pytest.mark.parametrize("skill", SKILL_NAMES)
def test_every_registered_skill_has_its_sim_presets(skill: str) -> None:
    for preset in skill_spec(skill).sim_presets:
        cfg = get_config(preset)
        assert cfg.task == skill and cfg.replace(num_envs=2).task == skill


def test_a_task_or_preset_outside_the_registries_is_refused_with_the_closest_names() -> None:
    with pytest.raises(UnknownNameError, match="did you mean 'rotate'"):
        InHandConfig(task="rotat")
    with pytest.raises(KeyError, match="did you mean 'rotate_z-'"):  # UnknownNameError is a KeyError
        get_config("rotate_z")


def test_rsl_rl_vecenv_contract() -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("rsl_rl")
    from rsl_rl.env import VecEnv

    from sim.envs.rsl import RslInHandEnv

    env = RslInHandEnv(InHandConfig(num_envs=2, num_threads=1, episode_s=0.1))
    assert isinstance(env, VecEnv)
    obs = env.get_observations()
    assert obs["policy"].shape == (2, 150) and obs["critic"].shape == (2, 169)
    env.episode_length_buf = torch.tensor([0, 1])
    seen = []
    for _ in range(2):
        obs, rew, dones, extras = env.step(torch.zeros(2, env.num_actions))
        seen.append(dones.tolist())
    assert rew.shape == (2,) and dones.dtype == torch.long
    assert extras["time_outs"].dtype == torch.bool
    assert seen == [[0, 1], [1, 0]]  # max length 2; env 1 started one step in
    env.close()
