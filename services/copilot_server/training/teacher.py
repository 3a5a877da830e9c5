"""Teacher phase: rsl_rl PPO with an asymmetric critic and a privileged-latent actor (DESIGN §7).

rsl_rl fits here as is: ``OnPolicyRunner`` builds ``PPO`` from a dict config; the actor is our
:class:`~services.copilot_server.policy.LatentMLPModel` (resolved by its dotted name), the critic a plain
``MLPModel`` over the observation and the raw privileged vector. We drive the runner's algorithm with our own
linear loop (same steps as ``OnPolicyRunner.learn``) because we want a tqdm bar, CSV metrics with each reward
term, small exported checkpoints and a resume that counts env-steps rather than iterations.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner

from services.copilot_server.policy import LatentMLPModel, TeacherPolicy
from services.copilot_server.training.metrics import EpisodeStats, MetricsLog


@dataclass(frozen=True)
class TeacherConfig:
    """PPO and network settings; frozen, one instance per run (recorded in the checkpoint config)."""

    num_steps_per_env: int = 24
    actor_hidden: tuple[int, ...] = (256, 128)
    critic_hidden: tuple[int, ...] = (256, 128)
    encoder_hidden: tuple[int, ...] = (64, 32)
    latent_dim: int = 8
    init_std: float = 0.4
    learning_rate: float = 5e-4
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.0
    desired_kl: float = 0.016
    max_grad_norm: float = 1.0
    policy_group: str = "policy"
    privileged_group: str = "privileged"
    student_actor: bool = False
    """PPO on a student-shaped actor (``AdaptMLPModel``, plain observation only) instead of the privileged teacher:
    RL fine-tuning of a distilled student. The critic keeps the privileged input."""
    adapt_hidden: tuple[int, ...] = (256, 128)

    def _actor_cfg(self) -> dict[str, Any]:
        dist = {"class_name": "GaussianDistribution", "init_std": self.init_std, "std_type": "scalar"}
        if self.student_actor:
            return {
                "class_name": "services.copilot_server.policy:AdaptMLPModel",
                "hidden_dims": list(self.actor_hidden),
                "activation": "elu",
                "obs_normalization": True,
                "latent_dim": self.latent_dim,
                "adapt_dims": list(self.adapt_hidden),
                "distribution_cfg": dist,
            }
        return {
            "class_name": "services.copilot_server.policy:LatentMLPModel",
            "hidden_dims": list(self.actor_hidden),
            "activation": "elu",
            "obs_normalization": True,
            "privileged_group": self.privileged_group,
            "latent_dim": self.latent_dim,
            "encoder_dims": list(self.encoder_hidden),
            "distribution_cfg": dist,
        }

    def rsl_rl_cfg(self) -> dict[str, Any]:
        """The rsl_rl 6 train config (``obs_groups`` map rsl_rl's sets to the env's groups)."""
        actor_groups = [self.policy_group] if self.student_actor else [self.policy_group, self.privileged_group]
        return {
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": 10**9,  # we save ourselves
            "obs_groups": {
                "actor": actor_groups,
                "critic": [self.policy_group, self.privileged_group],
            },
            "actor": self._actor_cfg(),
            "critic": {
                "class_name": "MLPModel",
                "hidden_dims": list(self.critic_hidden),
                "activation": "elu",
                "obs_normalization": True,
            },
            "algorithm": {
                "class_name": "PPO",
                "learning_rate": self.learning_rate,
                "num_learning_epochs": self.num_learning_epochs,
                "num_mini_batches": self.num_mini_batches,
                "clip_param": self.clip_param,
                "gamma": self.gamma,
                "lam": self.lam,
                "entropy_coef": self.entropy_coef,
                "desired_kl": self.desired_kl,
                "max_grad_norm": self.max_grad_norm,
                "schedule": "adaptive",
                "value_loss_coef": 1.0,
                "use_clipped_value_loss": True,
            },
            "check_for_nan": True,
        }

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class TeacherTrainer:
    """Owns the runner, the metrics log and the resume state of one teacher run."""

    def __init__(self, env: VecEnv, cfg: TeacherConfig, run_dir: Path) -> None:
        self.env, self.cfg, self.run_dir = env, cfg, run_dir
        self.runner = OnPolicyRunner(env, copy.deepcopy(cfg.rsl_rl_cfg()), log_dir=None, device="cpu")
        self.env_steps = 0
        self.state_path = run_dir / "teacher_state.pt"

    @property
    def actor(self) -> LatentMLPModel:
        return self.runner.alg.get_policy()  # type: ignore[return-value]

    def deterministic(self) -> TeacherPolicy:
        return TeacherPolicy.from_model(self.actor)

    def save(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.runner.save(str(self.state_path), infos={"env_steps": self.env_steps})

    def init_from(self, path: Path) -> None:
        """Warm-start the actor (normalizers, encoder, head) from an exported ``teacher.safetensors``.

        The critic starts fresh; pair this with ``critic_warmup`` iterations in :meth:`learn` so the first PPO
        updates do not follow advantages from an untrained value function.
        """
        from safetensors.torch import load_file

        sd = load_file(str(path))
        actor = self.actor
        parts = {"obs_normalizer": actor.obs_normalizer, "priv_normalizer": actor.priv_normalizer}
        parts |= {"encoder": actor.encoder, "head": actor.mlp}
        for prefix, module in parts.items():
            sub = {k[len(prefix) + 1 :]: v for k, v in sd.items() if k.startswith(prefix + ".")}
            try:
                module.load_state_dict(sub)
            except RuntimeError as err:
                raise ValueError(f"{path}: {prefix} does not fit this teacher's shapes: {err}") from None

    def load(self) -> bool:
        if not self.state_path.is_file():
            return False
        infos = self.runner.load(str(self.state_path)) or {}
        self.env_steps = int(infos.get("env_steps", 0))
        return True

    def learn(
        self,
        total_steps: int,
        log: MetricsLog,
        every: int = 10,
        on_checkpoint: Callable[[TeacherTrainer], None] | None = None,
        critic_warmup: int = 0,
    ) -> None:
        """PPO until ``total_steps`` env-steps; checkpoints every ``every`` iterations (and at the end).

        The first ``critic_warmup`` iterations train only the critic (the actor's parameters are frozen), for a
        warm-started actor with a fresh critic.
        """
        from tqdm import tqdm

        alg, env = self.runner.alg, self.env
        per_iter = self.cfg.num_steps_per_env * env.num_envs
        stats = EpisodeStats()
        obs = env.get_observations()
        alg.train_mode()
        bar = tqdm(total=total_steps, initial=min(self.env_steps, total_steps), unit="step", unit_scale=True)
        it = 0
        while self.env_steps < total_steps:
            with torch.inference_mode():
                for _ in range(self.cfg.num_steps_per_env):  # rollout: act, step, record
                    actions = alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions)
                    alg.process_env_step(obs, rewards, dones, extras)
                    stats.add(rewards, dones, extras)
                alg.compute_returns(obs)  # GAE over the rollout, bootstrapped from the last value
            frozen = it < critic_warmup
            for p in self.actor.parameters():
                p.requires_grad_(not frozen)
            losses, _ = alg.update()  # PPO epochs over minibatches
            losses["entropy"] = -losses["entropy"]  # rsl_rl reports the entropy loss; the log keeps the entropy
            if frozen:  # the adaptive schedule saw KL = 0 and raised the rate; the actor must start at the base rate
                alg.learning_rate = self.cfg.learning_rate
                for group in alg.optimizer.param_groups:
                    group["lr"] = self.cfg.learning_rate
            self.env_steps += per_iter
            it += 1
            row = {"env_steps": self.env_steps, "lr": alg.learning_rate, **losses, **stats.flush()}
            row["action_std"] = float(self.actor.output_std.detach().mean()) if self.actor.distribution else 0.0
            log.write(row)
            bar.update(per_iter)
            bar.set_postfix(
                rew=f"{row.get('episode_reward', float('nan')):.2f}", len=f"{row.get('episode_length', 0):.0f}"
            )
            if it % every == 0 or self.env_steps >= total_steps:
                self.save()
                if on_checkpoint:
                    on_checkpoint(self)
        bar.close()
