"""Student phase: regress the teacher's privileged latent from observations alone (DESIGN §7).

DAgger-style: the student drives the env (so it learns on its own state distribution), the teacher labels each
visited state with its latent ``z = enc(e)`` and its action. Loss::

    L = ‖adapt(o) − z‖² + β·‖head(o, adapt(o)) − head(o, z)‖²

The head and the observation normalizer are the teacher's, frozen; only ``adapt`` learns (unless
``train_head``: then the copied head also learns from the action term, DAgger behaviour cloning).

rsl_rl's ``Distillation`` does not fit here: it behaviour-clones the teacher's actions through a fresh student
network and has no latent target, so the latent regression (and the frozen shared head) live in this file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from rsl_rl.env import VecEnv

from services.copilot_server.policy import StudentPolicy, TeacherPolicy
from services.copilot_server.training.metrics import EpisodeStats, MetricsLog


@dataclass(frozen=True)
class StudentConfig:
    """Distillation settings."""

    adapt_hidden: tuple[int, ...] = (256, 128)
    learning_rate: float = 1e-3
    action_weight: float = 1.0
    rollout_steps: int = 16
    epochs: int = 2
    minibatch: int = 2048
    teacher_mix_until: float = 0.2
    """Fraction of the run during which the teacher's action is executed with decaying probability."""
    train_head: bool = False
    """Also train the (copied) action head on the action loss, DAgger behaviour cloning on top of the latent
    regression: for objects whose latent the observation cannot pin down (the apple's mass and CoM), the head
    learns the action that suits every object the observation could be."""
    policy_group: str = "policy"
    privileged_group: str = "privileged"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class StudentTrainer:
    """Owns the student, its optimizer and its resume state."""

    def __init__(self, env: VecEnv, teacher: TeacherPolicy, cfg: StudentConfig, run_dir: Path) -> None:
        self.env, self.teacher, self.cfg, self.run_dir = env, teacher.eval().requires_grad_(False), cfg, run_dir
        self.student = StudentPolicy.from_teacher(teacher, cfg.adapt_hidden)
        params = list(self.student.adapt.parameters())
        if cfg.train_head:
            self.student.head.requires_grad_(True)
            params += list(self.student.head.parameters())
        self.optim = torch.optim.Adam(params, lr=cfg.learning_rate)
        self.env_steps = 0
        self.state_path = run_dir / "student_state.pt"

    def save(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.save(
            {"student": self.student.state_dict(), "optim": self.optim.state_dict(), "env_steps": self.env_steps},
            self.state_path,
        )

    def load(self) -> bool:
        if not self.state_path.is_file():
            return False
        state = torch.load(self.state_path, weights_only=False)
        self.student.load_state_dict(state["student"])
        self.optim.load_state_dict(state["optim"])
        self.env_steps = int(state["env_steps"])
        return True

    def loss(self, obs: torch.Tensor, priv: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        with torch.no_grad():
            z = self.teacher.latent(priv)
            a_teacher = self.teacher(obs, priv)  # the teacher's own head: the student's may be training
        z_hat = self.student.latent(obs)
        latent_loss = (z_hat - z).pow(2).mean()
        action_loss = (self.student.act_with_latent(obs, z_hat) - a_teacher).pow(2).mean()
        total = latent_loss + self.cfg.action_weight * action_loss
        return total, {"latent_mse": latent_loss.item(), "action_mse": action_loss.item()}

    def learn(
        self,
        total_steps: int,
        log: MetricsLog,
        every: int = 20,
        on_checkpoint: Callable[[StudentTrainer], None] | None = None,
    ) -> None:
        from tqdm import tqdm

        env, cfg = self.env, self.cfg
        per_iter = cfg.rollout_steps * env.num_envs
        stats = EpisodeStats()
        obs_td = env.get_observations()
        bar = tqdm(total=total_steps, initial=min(self.env_steps, total_steps), unit="step", unit_scale=True)
        it = 0
        while self.env_steps < total_steps:
            mix = max(0.0, 1.0 - self.env_steps / max(1.0, cfg.teacher_mix_until * total_steps))
            buf_o, buf_e = [], []
            with torch.inference_mode():
                for _ in range(cfg.rollout_steps):  # the student acts; the teacher's action with prob. `mix`
                    o, e = obs_td[cfg.policy_group], obs_td[cfg.privileged_group]
                    buf_o.append(o.clone())
                    buf_e.append(e.clone())
                    a = self.student(o)
                    if mix > 0:
                        use_t = torch.rand(a.shape[0], 1) < mix
                        a = torch.where(use_t, self.teacher(o, e), a)
                    obs_td, rewards, dones, extras = env.step(a.clamp(-1, 1))
                    stats.add(rewards, dones, extras)
            obs_all, priv_all = torch.cat(buf_o), torch.cat(buf_e)
            parts: dict[str, float] = {}
            for _ in range(cfg.epochs):  # regression epochs over the rollout
                perm = torch.randperm(obs_all.shape[0])
                for i in range(0, len(perm), cfg.minibatch):
                    idx = perm[i : i + cfg.minibatch]
                    loss, parts = self.loss(obs_all[idx], priv_all[idx])
                    self.optim.zero_grad()
                    loss.backward()
                    self.optim.step()
            self.env_steps += per_iter
            it += 1
            row = {"env_steps": self.env_steps, "teacher_mix": mix, **parts, **stats.flush()}
            log.write(row)
            bar.update(per_iter)
            bar.set_postfix(z=f"{parts.get('latent_mse', 0):.4f}", rew=f"{row.get('episode_reward', float('nan')):.2f}")
            if it % every == 0 or self.env_steps >= total_steps:
                self.save()
                if on_checkpoint:
                    on_checkpoint(self)
        bar.close()
