"""rsl_rl ``VecEnv`` over ``sim.envs.inhand.InHandVecEnv``: one batch across objects and axes.

The sim's env is numpy, one object and one axis per instance; this adapter concatenates several instances
(e.g. ping-pong, tennis, apple × z+, z−) into one batch so one policy learns all of them, and speaks rsl_rl:
a ``TensorDict`` with groups ``policy`` (the actor observation) and ``privileged`` (the 19-d privileged
vector, split off the sim's ``critic`` group), ``time_outs`` in extras, the per-term episode sums in
``extras["episode"]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from services.common.skills import skill_spec
from services.copilot_server.checkpoint import ObsSpec

OBJECTS = ("pingpong", "tennis", "apple")


@dataclass(frozen=True)
class EnvSpec:
    """What the shipped config needs to know about the env a policy was trained in."""

    objects: tuple[str, ...]
    axes: tuple[str, ...]
    control_hz: float
    action_scale: float
    joint_lower: tuple[float, ...]
    joint_upper: tuple[float, ...]
    obs: ObsSpec
    priv_dim: int
    env_config: dict[str, Any]


def resolve_objects(objects: str) -> tuple[str, ...]:
    names = OBJECTS if objects == "all" else tuple(o for o in objects.split(",") if o)
    unknown = [o for o in names if o not in OBJECTS]
    if unknown:
        raise ValueError(f"unknown objects {unknown}; choose from {list(OBJECTS)} or 'all'")
    return names


def sim_config(skill: str, obj: str, preset: str, num_envs: int, threads: int, seed: int, **over: Any) -> Any:
    """The sim's frozen config for one (object, preset) instance, with the skill's reward overrides on top.

    The overrides and why they were chosen live in the skill registry (``services/common/skills.py``).
    """
    import dataclasses

    from sim.envs.config import get_config

    cfg = get_config(preset).replace(obj=obj, num_envs=num_envs, num_threads=threads, seed=seed)
    rewards = dataclasses.replace(cfg.rewards, **skill_spec(skill).reward_overrides)
    return cfg.replace(rewards=rewards, **over)


class CopilotVecEnv(VecEnv):
    """Concatenation of ``InHandVecEnv`` instances as one rsl_rl ``VecEnv`` (CPU tensors)."""

    def __init__(self, envs: list[Any], random_start: bool = True) -> None:
        self.envs = envs
        self.sizes = [e.num_envs for e in envs]
        self.num_envs = sum(self.sizes)
        self.num_actions = envs[0].num_actions
        self.max_episode_length = int(envs[0].max_episode_length)
        self.device = "cpu"
        self.cfg = {"envs": [_cfg_json(e.cfg) for e in envs]}
        self.policy_dim = None
        obs = [e.reset() for e in envs]
        if random_start:  # spread time-outs so the batch does not reset in lockstep
            for e in envs:
                e.episode_length_buf[:] = np.random.default_rng(e.cfg.seed).integers(
                    0, e.max_episode_length, e.num_envs
                )
        self._obs = self._merge(obs)

    @property
    def episode_length_buf(self) -> torch.Tensor:  # type: ignore[override]
        return torch.from_numpy(np.concatenate([e.episode_length_buf for e in self.envs]))

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        v = np.asarray(value)
        for e, part in zip(self.envs, np.split(v, np.cumsum(self.sizes)[:-1]), strict=True):
            e.episode_length_buf[:] = part

    def _merge(self, obs: list[dict[str, np.ndarray]]) -> TensorDict:
        policy = np.concatenate([o["policy"] for o in obs])
        critic = np.concatenate([o["critic"] for o in obs])
        d = policy.shape[1]
        return TensorDict(
            {"policy": torch.from_numpy(policy), "privileged": torch.from_numpy(np.ascontiguousarray(critic[:, d:]))},
            batch_size=[self.num_envs],
        )

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        acts = np.split(actions.detach().cpu().numpy().astype(np.float64), np.cumsum(self.sizes)[:-1])
        obs, rew, term, trunc, episode = [], [], [], [], {}
        weights: dict[str, float] = {}
        for e, a in zip(self.envs, acts, strict=True):
            o, r, te, tr, info = e.step(a)
            obs.append(o)
            rew.append(r)
            term.append(te)
            trunc.append(tr)
            n_done = float(np.sum(te | tr))
            for k, v in info.get("episode", {}).items():  # average finished episodes across instances
                episode[k] = episode.get(k, 0.0) + v * n_done
                weights[k] = weights.get(k, 0.0) + n_done
        self._obs = self._merge(obs)
        terminated, truncated = np.concatenate(term), np.concatenate(trunc)
        extras: dict[str, Any] = {"time_outs": torch.from_numpy(truncated.astype(np.float32))}
        if episode:
            extras["episode"] = {k: v / max(weights[k], 1.0) for k, v in episode.items()}
        dones = torch.from_numpy((terminated | truncated).astype(np.float32))
        return self._obs, torch.from_numpy(np.concatenate(rew).astype(np.float32)), dones, extras

    def close(self) -> None:
        for e in self.envs:
            e.close()


def _cfg_json(cfg: Any) -> dict[str, Any]:
    return asdict(cfg)


def obs_spec_of(env: Any) -> ObsSpec:
    """The engine-side description of the sim's policy observation (see ``sim/envs/inhand.py``)."""
    c = env.cfg
    return ObsSpec(history=c.history, force_scale=c.force_scale, force_clip=3.0)


def make_env(
    skill: str, objects: str, num_envs: int, threads: int, seed: int, presets: str = "", **over: Any
) -> tuple[CopilotVecEnv, EnvSpec]:
    """One batch over ``objects`` × the skill's presets (axes), ``num_envs`` split evenly.

    ``presets`` (comma-separated) replaces the skill's list; naming one twice gives it twice the envs
    (``rotate_z+,rotate_z-,rotate_z-`` trains the clockwise axis on two thirds of the batch).
    """
    from sim.envs.inhand import InHandVecEnv

    names = resolve_objects(objects)
    own = skill_spec(skill).sim_presets
    chosen = tuple(p for p in presets.split(",") if p) or own
    unknown = [p for p in chosen if p not in own]
    if unknown:
        raise ValueError(f"presets {unknown} are not {skill!r} presets; choose from {list(own)}")
    parts = [(o, p) for o in names for p in chosen]
    per = max(1, num_envs // len(parts))
    envs = [
        InHandVecEnv(sim_config(skill, o, p, per, threads, seed * 1000 + k, **over)) for k, (o, p) in enumerate(parts)
    ]
    vec = CopilotVecEnv(envs)
    e0 = envs[0]
    axes = tuple(dict.fromkeys(e.cfg.axis for e in envs))
    spec = EnvSpec(
        objects=names,
        axes=axes,
        control_hz=float(e0.cfg.control_hz),
        action_scale=float(e0.cfg.action_scale),
        joint_lower=tuple(float(x) for x in e0.q_lo),
        joint_upper=tuple(float(x) for x in e0.q_hi),
        obs=obs_spec_of(e0),
        priv_dim=int(vec.get_observations()["privileged"].shape[1]),
        env_config=_cfg_json(e0.cfg) | {"presets": list(chosen), "objects": list(names)},
    )
    return vec, spec
