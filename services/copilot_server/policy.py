"""IMCopilot networks (DESIGN §7): the teacher with a privileged-latent encoder, and the deployable student.

Teacher (``LatentMLPModel``, an rsl_rl ``MLPModel``): ``a = head([norm(o) ‖ enc(norm(e))])`` where ``o`` is the
actor observation (3-step history + axis) and ``e`` the privileged vector (object pose, velocities, mass, CoM,
friction, scale); ``enc`` squeezes ``e`` to an ``latent_dim``-d embedding ``z``.

Student (``StudentPolicy``): ``a = head([norm(o) ‖ adapt(norm(o))])``; ``adapt`` regresses ``z`` from ``o`` alone,
``head`` and ``norm`` are the teacher's (frozen). This is the module that ships and serves.
"""

from __future__ import annotations

import copy

import torch
from jaxtyping import Float
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP, EmpiricalNormalization
from tensordict import TensorDict
from torch import Tensor, nn


class LatentMLPModel(MLPModel):
    """rsl_rl ``MLPModel`` whose privileged observation group is encoded to a compact latent before the head.

    ``obs_groups[obs_set]`` names the plain groups and the privileged group; the privileged one is normalized on
    its own, encoded to ``latent_dim`` and concatenated after the (normalized) plain observations.
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (256, 128),
        activation: str = "elu",
        obs_normalization: bool = True,
        distribution_cfg: dict | None = None,
        privileged_group: str = "privileged",
        latent_dim: int = 8,
        encoder_dims: tuple[int, ...] | list[int] = (64, 32),
    ) -> None:
        super().__init__(
            obs,
            obs_groups,
            obs_set,
            output_dim,
            hidden_dims=hidden_dims,
            activation=activation,
            obs_normalization=obs_normalization,
            distribution_cfg=distribution_cfg,
        )
        if privileged_group not in self.obs_groups:
            raise ValueError(f"privileged group {privileged_group!r} not among {obs_set!r} groups {self.obs_groups}")
        self.privileged_group = privileged_group
        self.plain_groups = [g for g in self.obs_groups if g != privileged_group]
        self.plain_dim = sum(int(obs[g].shape[-1]) for g in self.plain_groups)
        self.priv_dim = int(obs[privileged_group].shape[-1])
        self.latent_dim = latent_dim
        # Rebuild the normalizer and the head for the split input (the parent sized them for the plain concat).
        self.obs_normalizer = EmpiricalNormalization(self.plain_dim) if obs_normalization else nn.Identity()
        self.priv_normalizer = EmpiricalNormalization(self.priv_dim) if obs_normalization else nn.Identity()
        # tanh bounds z, so the student regresses a bounded target.
        self.encoder = MLP(self.priv_dim, latent_dim, encoder_dims, activation, last_activation="tanh")
        out = self.distribution.input_dim if self.distribution is not None else output_dim
        self.mlp = MLP(self.plain_dim + latent_dim, out, hidden_dims, activation)
        if self.distribution is not None:
            self.distribution.init_mlp_weights(self.mlp)

    def plain_obs(self, obs: TensorDict) -> Float[Tensor, "b o"]:
        return torch.cat([obs[g] for g in self.plain_groups], dim=-1)

    def encode(self, obs: TensorDict) -> Float[Tensor, "b z"]:
        """The privileged latent ``z`` (what the student regresses)."""
        return self.encoder(self.priv_normalizer(obs[self.privileged_group]))

    def get_latent(self, obs: TensorDict, masks: Tensor | None = None, hidden_state: object = None) -> Tensor:
        return torch.cat([self.obs_normalizer(self.plain_obs(obs)), self.encode(obs)], dim=-1)

    def update_normalization(self, obs: TensorDict) -> None:
        if self.obs_normalization:
            self.obs_normalizer.update(self.plain_obs(obs))  # type: ignore[operator]
            self.priv_normalizer.update(obs[self.privileged_group])  # type: ignore[operator]

    def _get_latent_dim(self) -> int:
        # Only used by the parent constructor, before the split is known; the head is rebuilt afterwards.
        return self.obs_dim


class AdaptMLPModel(MLPModel):
    """rsl_rl ``MLPModel`` shaped like the student, ``head([norm(o) ‖ adapt(norm(o))])``, on the plain observation.

    For PPO fine-tuning of a distilled student on its own observations (no privileged input): where the
    observation cannot pin the teacher's latent down (the apple's mass and pose under the fingers), the student
    drops what the teacher holds, and RL on the student's own inputs recovers it. The normalizer stays the
    distilled student's (its head was trained on those statistics).
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (256, 128),
        activation: str = "elu",
        obs_normalization: bool = True,
        distribution_cfg: dict | None = None,
        latent_dim: int = 8,
        adapt_dims: tuple[int, ...] | list[int] = (256, 128),
    ) -> None:
        super().__init__(
            obs,
            obs_groups,
            obs_set,
            output_dim,
            hidden_dims=hidden_dims,
            activation=activation,
            obs_normalization=obs_normalization,
            distribution_cfg=distribution_cfg,
        )
        self.latent_dim = latent_dim
        self.adapt = MLP(self.obs_dim, latent_dim, adapt_dims, activation, last_activation="tanh")
        out = self.distribution.input_dim if self.distribution is not None else output_dim
        self.mlp = MLP(self.obs_dim + latent_dim, out, hidden_dims, activation)
        if self.distribution is not None:
            self.distribution.init_mlp_weights(self.mlp)

    def get_latent(self, obs: TensorDict, masks: Tensor | None = None, hidden_state: object = None) -> Tensor:
        x = super().get_latent(obs, masks, hidden_state)
        return torch.cat([x, self.adapt(x)], dim=-1)

    def update_normalization(self, obs: TensorDict) -> None:
        """Frozen: the statistics are the distilled student's."""

    def load_student(self, student: StudentPolicy) -> None:
        self.obs_normalizer.load_state_dict(student.obs_normalizer.state_dict())
        self.adapt.load_state_dict(student.adapt.state_dict())
        self.mlp.load_state_dict(student.head.state_dict())

    def to_student(self) -> StudentPolicy:
        """A frozen deterministic :class:`StudentPolicy` with this actor's weights."""
        head_hidden = [m.out_features for m in self.mlp if isinstance(m, nn.Linear)][:-1]
        adapt_hidden = [m.out_features for m in self.adapt if isinstance(m, nn.Linear)][:-1]
        out = StudentPolicy(self.obs_dim, self.latent_dim, self.mlp[-1].out_features, head_hidden, adapt_hidden)
        out.obs_normalizer.load_state_dict(self.obs_normalizer.state_dict())
        out.adapt.load_state_dict(self.adapt.state_dict())
        out.head.load_state_dict(self.mlp.state_dict())
        return out.eval().requires_grad_(False)


class StudentPolicy(nn.Module):
    """Deployable policy: ``Δθ = head([norm(o) ‖ adapt(norm(o))])``, deterministic, no privileged input.

    Args:
        obs_dim: actor observation size (history × per-step + axis).
        latent_dim: size of the teacher's privileged latent.
        head_hidden: hidden sizes of the action head (must match the teacher's).
        adapt_hidden: hidden sizes of the latent estimator.
        num_actions: 22 for one hand.
    """

    def __init__(
        self,
        obs_dim: int,
        latent_dim: int,
        num_actions: int,
        head_hidden: tuple[int, ...] | list[int] = (256, 128),
        adapt_hidden: tuple[int, ...] | list[int] = (256, 128),
        activation: str = "elu",
    ) -> None:
        super().__init__()
        self.obs_dim, self.latent_dim, self.num_actions = obs_dim, latent_dim, num_actions
        self.obs_normalizer = EmpiricalNormalization(obs_dim)
        self.adapt = MLP(obs_dim, latent_dim, adapt_hidden, activation, last_activation="tanh")
        self.head = MLP(obs_dim + latent_dim, num_actions, head_hidden, activation)

    @classmethod
    def from_teacher(cls, teacher: TeacherPolicy, adapt_hidden: tuple[int, ...] = (256, 128)) -> StudentPolicy:
        """A student sharing the teacher's normalizer and head (copied, then frozen)."""
        head_hidden = [m.out_features for m in teacher.head if isinstance(m, nn.Linear)][:-1]
        student = cls(teacher.obs_dim, teacher.latent_dim, teacher.num_actions, head_hidden, adapt_hidden)
        student.obs_normalizer = copy.deepcopy(teacher.obs_normalizer)
        student.head = copy.deepcopy(teacher.head)
        for p in list(student.head.parameters()) + list(student.obs_normalizer.parameters()):
            p.requires_grad_(False)
        return student

    def latent(self, obs: Float[Tensor, "b o"]) -> Float[Tensor, "b z"]:
        return self.adapt(self.obs_normalizer(obs))

    def forward(self, obs: Float[Tensor, "b o"]) -> Float[Tensor, "b a"]:
        x = self.obs_normalizer(obs)
        return self.head(torch.cat([x, self.adapt(x)], dim=-1))

    def act_with_latent(self, obs: Float[Tensor, "b o"], z: Float[Tensor, "b z"]) -> Float[Tensor, "b a"]:
        """The head driven by a given latent (the teacher's, for action matching)."""
        return self.head(torch.cat([self.obs_normalizer(obs), z], dim=-1))


class TeacherPolicy(nn.Module):
    """Deterministic teacher for evaluation/export: ``Δθ = head([norm(o) ‖ enc(norm(e))])``."""

    def __init__(
        self,
        obs_dim: int,
        priv_dim: int,
        latent_dim: int,
        num_actions: int,
        head_hidden: tuple[int, ...] | list[int] = (256, 128),
        encoder_hidden: tuple[int, ...] | list[int] = (64, 32),
        activation: str = "elu",
    ) -> None:
        super().__init__()
        self.obs_dim, self.priv_dim, self.latent_dim, self.num_actions = obs_dim, priv_dim, latent_dim, num_actions
        self.obs_normalizer = EmpiricalNormalization(obs_dim)
        self.priv_normalizer = EmpiricalNormalization(priv_dim)
        self.encoder = MLP(priv_dim, latent_dim, encoder_hidden, activation, last_activation="tanh")
        self.head = MLP(obs_dim + latent_dim, num_actions, head_hidden, activation)

    @classmethod
    def from_model(cls, model: LatentMLPModel) -> TeacherPolicy:
        """A frozen deterministic copy of a training-time teacher actor."""
        head_hidden = [m.out_features for m in model.mlp if isinstance(m, nn.Linear)][:-1]
        enc_hidden = [m.out_features for m in model.encoder if isinstance(m, nn.Linear)][:-1]
        out = cls(
            model.plain_dim, model.priv_dim, model.latent_dim, model.mlp[-1].out_features, head_hidden, enc_hidden
        )
        out.load_state_dict(
            {
                **{f"obs_normalizer.{k}": v for k, v in model.obs_normalizer.state_dict().items()},
                **{f"priv_normalizer.{k}": v for k, v in model.priv_normalizer.state_dict().items()},
                **{f"encoder.{k}": v for k, v in model.encoder.state_dict().items()},
                **{f"head.{k}": v for k, v in model.mlp.state_dict().items()},
            }
        )
        return out.eval().requires_grad_(False)

    def latent(self, priv: Float[Tensor, "b e"]) -> Float[Tensor, "b z"]:
        return self.encoder(self.priv_normalizer(priv))

    def forward(self, obs: Float[Tensor, "b o"], priv: Float[Tensor, "b e"]) -> Float[Tensor, "b a"]:
        return self.head(torch.cat([self.obs_normalizer(obs), self.latent(priv)], dim=-1))
