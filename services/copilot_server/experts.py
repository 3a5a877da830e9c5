"""Per-object experts behind one skill: a router picks, from the student's own observation, whose policy acts.

One ``rotate`` policy trained on all three objects at once turned the tennis ball but dropped the ping-pong
ball; a policy trained on the ping-pong ball alone turned it and forgot the others (figures in the README).
So a skill may ship as a set of experts, one per object, each a full teacher/student pair trained by
``dexmode train copilot --object <name>``, plus a router: a small classifier from the student's observation
(joint history, fingertip forces, axis) to the object in hand. The object's size shows in the grasp, so the
router needs no new input and the contract (``HandObservation``) is unchanged. Routing is hard top-1 on the
evidence a stream accumulated::

    e_t = decay·e_{t−1} + log softmax(router(norm(o_t)))      k = argmax e_t      a = expert_k(o_t)

(``Act``, which has no stream, routes by its one observation.)

``dexmode train copilot-experts`` (``training/router.py``) trains the router and writes one skill checkpoint,
which this module loads:

    <skill>/student.safetensors   experts.<i>.* (each a StudentPolicy), router_normalizer.*, router.*
    <skill>/teacher.safetensors   experts.<i>.* (each a TeacherPolicy; evaluation only, told the object)
    <skill>/config.json           SkillConfig with ``experts`` (names in router order), each expert's record
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from jaxtyping import Float, Int
from rsl_rl.modules import MLP, EmpiricalNormalization
from safetensors.torch import load_file
from torch import Tensor, nn

from services.copilot_server.checkpoint import SkillConfig, load_config, skill_dir
from services.copilot_server.policy import StudentPolicy, TeacherPolicy


class ExpertMixture(nn.Module):
    """Top-1 routed students; behaves like one :class:`StudentPolicy` (``forward(obs) -> Δθ``)."""

    def __init__(
        self,
        experts: Sequence[StudentPolicy],
        names: Sequence[str],
        router_hidden: Sequence[int] = (128, 64),
        decay: float = 0.95,
    ) -> None:
        super().__init__()
        self.decay = decay
        if len(experts) != len(names) or len(experts) < 2:
            raise ValueError(f"need ≥ 2 experts, one name each; got {len(experts)} experts, {len(names)} names")
        dims = {(e.obs_dim, e.num_actions) for e in experts}
        if len(dims) != 1:
            raise ValueError(f"experts disagree on (obs_dim, num_actions): {sorted(dims)}")
        self.names = tuple(names)
        self.obs_dim, self.num_actions = experts[0].obs_dim, experts[0].num_actions
        self.experts = nn.ModuleList(experts)
        self.router_normalizer = EmpiricalNormalization(self.obs_dim)
        self.router = MLP(self.obs_dim, len(experts), list(router_hidden), "elu")

    def logits(self, obs: Float[Tensor, "b o"]) -> Float[Tensor, "b k"]:
        return self.router(self.router_normalizer(obs))

    def route(self, obs: Float[Tensor, "b o"]) -> Int[Tensor, " b"]:
        return self.logits(obs).argmax(dim=-1)

    def evidence(self, obs: Float[Tensor, "b o"], prior: Float[Tensor, "b k"] | None) -> Float[Tensor, "b k"]:
        """Decayed sum of the router's log-probabilities over a stream: ``e_t = decay·e_{t−1} + log p(k | o_t)``.

        The object does not change within a stream, so evidence accumulated over its steps routes far better
        than one step alone (a grasp mid-turn can look like another object's); ``prior=None`` starts a stream.
        """
        logp = torch.log_softmax(self.logits(obs), dim=-1)
        return logp if prior is None else self.decay * prior + logp

    def act(self, obs: Float[Tensor, "b o"], route: Int[Tensor, " b"]) -> Float[Tensor, "b a"]:
        """Each row's action from the expert ``route`` names."""
        if obs.shape[0] == 1:  # serving: run only the chosen expert
            return self.experts[int(route[0])](obs)
        out = torch.stack([e(obs) for e in self.experts])  # [K, B, A]
        return out[route, torch.arange(obs.shape[0])]

    def step(
        self, obs: Float[Tensor, "b o"], evidence: Float[Tensor, "b k"] | None, fresh: Tensor | None = None
    ) -> tuple[Float[Tensor, "b a"], Float[Tensor, "b k"]]:
        """One step of ``b`` streams: their evidence updated (restarted where ``fresh``), the routed actions."""
        if evidence is not None and fresh is not None:
            evidence = torch.where(fresh[:, None], 0.0, evidence)
        evidence = self.evidence(obs, evidence)
        return self.act(obs, evidence.argmax(dim=-1)), evidence

    def forward(self, obs: Float[Tensor, "b o"]) -> Float[Tensor, "b a"]:
        """One step with no stream history (``Act``): routed by this observation alone."""
        return self.act(obs, self.route(obs))


class TeacherSet(nn.Module):
    """The experts' privileged teachers, for evaluation: the oracle is told the object, so no router."""

    def __init__(self, teachers: Sequence[TeacherPolicy], names: Sequence[str]) -> None:
        super().__init__()
        self.names = tuple(names)
        self.experts = nn.ModuleList(teachers)

    def for_object(self, name: str) -> TeacherPolicy:
        if name not in self.names:
            raise ValueError(f"no expert for object {name!r}; experts: {list(self.names)}")
        return self.experts[self.names.index(name)]  # type: ignore[return-value]


def single_student(cfg: SkillConfig) -> StudentPolicy:
    """An untrained single (non-expert) student shaped like ``cfg``."""
    return StudentPolicy(cfg.obs.obs_dim, cfg.latent_dim, cfg.obs.hand_dof, cfg.head_hidden, cfg.adapt_hidden)


def single_teacher(cfg: SkillConfig) -> TeacherPolicy:
    """An untrained single (non-expert) teacher shaped like ``cfg``."""
    return TeacherPolicy(
        cfg.obs.obs_dim, cfg.priv_dim, cfg.latent_dim, cfg.obs.hand_dof, cfg.head_hidden, cfg.encoder_hidden
    )


def build_student(cfg: SkillConfig) -> StudentPolicy | ExpertMixture:
    """An untrained policy shaped like ``cfg`` (a plain student, or the experts and their router)."""
    if not cfg.experts:
        return single_student(cfg)
    return ExpertMixture([single_student(cfg) for _ in cfg.experts], cfg.experts, cfg.router_hidden, cfg.router_decay)


def load_student_policy(skill: str, root: Path | None = None) -> tuple[StudentPolicy | ExpertMixture, SkillConfig]:
    """The serving policy of a skill directory, frozen, with its config."""
    cfg = load_config(skill, root)
    policy = build_student(cfg)
    policy.load_state_dict(load_file(str(skill_dir(skill, root) / "student.safetensors")))
    return policy.eval().requires_grad_(False), cfg


def load_teacher_policy(skill: str, root: Path | None = None) -> TeacherPolicy | TeacherSet:
    """The privileged teacher of a skill directory (evaluation only), frozen: one policy or a set per expert."""
    cfg = load_config(skill, root)
    teacher: TeacherPolicy | TeacherSet = (
        TeacherSet([single_teacher(cfg) for _ in cfg.experts], cfg.experts) if cfg.experts else single_teacher(cfg)
    )
    teacher.load_state_dict(load_file(str(skill_dir(skill, root) / "teacher.safetensors")))
    return teacher.eval().requires_grad_(False)
