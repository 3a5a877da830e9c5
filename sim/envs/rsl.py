"""rsl_rl ``VecEnv`` adapter over ``InHandVecEnv`` (torch and tensordict are imported here only).

    env = RslInHandEnv(InHandConfig(num_envs=256))
    runner = OnPolicyRunner(env, train_cfg, log_dir, device="cpu")  # obs_groups: policy/critic

``get_observations()`` returns ``TensorDict({"policy": [N, 150], "critic": [N, 169]})``;
``step(actions)`` returns ``(obs, rewards [N], dones [N] long, extras)`` with
``extras["time_outs"]`` ``[N]`` bool and, when some episode ended, ``extras["episode"]``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from sim.envs.config import InHandConfig
from sim.envs.inhand import InHandVecEnv

try:  # subclass the real contract when rsl_rl is installed; duck typing otherwise
    from rsl_rl.env import VecEnv as _Base
except ImportError:  # pragma: no cover
    _Base = object  # type: ignore[assignment,misc]


class RslInHandEnv(_Base):  # type: ignore[misc,valid-type]
    """The in-hand env as an rsl_rl ``VecEnv`` (CPU tensors)."""

    def __init__(self, cfg: InHandConfig, device: str = "cpu") -> None:
        self.env = InHandVecEnv(cfg)
        self.cfg = cfg
        self.num_envs = cfg.num_envs
        self.num_actions = self.env.num_actions
        self.max_episode_length = self.env.max_episode_length
        self.device = device
        self._obs = self._wrap(self.env.reset(seed=cfg.seed))

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.from_numpy(self.env.episode_length_buf).to(self.device)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        # rsl_rl's init_at_random_ep_len writes random start lengths here
        self.env.episode_length_buf[:] = value.detach().cpu().numpy()

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        obs, rew, term, trunc, info = self.env.step(actions.detach().cpu().numpy())
        self._obs = self._wrap(obs)
        dones = torch.from_numpy(term | trunc).to(self.device, torch.long)
        extras: dict = {"time_outs": torch.from_numpy(trunc).to(self.device)}
        if "episode" in info:
            extras["episode"] = info["episode"]
        return self._obs, torch.from_numpy(rew).to(self.device, torch.float32), dones, extras

    def close(self) -> None:
        self.env.close()

    def _wrap(self, obs: dict) -> TensorDict:
        return TensorDict(
            {k: torch.from_numpy(v).to(self.device) for k, v in obs.items()},
            batch_size=[self.num_envs],
            device=self.device,
        )
