"""The copilot core (DESIGN §1, §7): skill policies, per-stream 3-step history, one policy step.

Both the gRPC servicer and the tools call this object; neither holds logic of its own.

    engine = CopilotEngine.from_checkpoints()
    stream = engine.open_stream()             # fresh history for one engaged hand
    cmd = engine.step(stream, hand_obs)       # Δθ from the student, q_t = clip(q_{t-1} + λ·Δθ)
    cmd = engine.act(hand_obs)                # stateless: history = this observation repeated

``q_{t-1}`` is the observation's ``prev_target`` (the last commanded targets), so the integration is exact
even when the gateway clipped or overrode the previous command.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from prometheus_client import Counter, Gauge, Histogram

from services.common.errors import ValidationError
from services.common.mirror import mirror_observation
from services.common.names import lookup
from services.common.skills import TRAINED_SIDE
from services.common.types import HandCommand, HandObservation
from services.copilot_server.checkpoint import AXES, ObsSpec, SkillConfig, available_skills
from services.copilot_server.experts import ExpertMixture, load_student_policy
from services.copilot_server.fastpath import FastMixture, FastStudent, fast_policy
from services.copilot_server.policy import StudentPolicy

log = logging.getLogger(__name__)

STEPS = Counter("dexmode_copilot_steps_total", "Copilot policy steps", ["skill"])
STEP_SECONDS = Histogram(
    "dexmode_copilot_step_seconds",
    "Copilot step time in the core",
    buckets=(1e-4, 2.5e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2),
)
STREAMS = Gauge("dexmode_copilot_active_streams", "Open Control streams")


def step_features(cfg: SkillConfig, obs: HandObservation) -> Float[np.ndarray, " s"]:
    """One history step ``[q̂ ‖ q̂_target]``, joints scaled to [−1, 1] over their ranges (float32)."""
    lo = np.asarray(cfg.joint_lower, dtype=np.float32)
    span = np.asarray(cfg.joint_upper, dtype=np.float32) - lo
    return np.concatenate([2.0 * (obs.joint_pos - lo) / span - 1.0, 2.0 * (obs.prev_target - lo) / span - 1.0]).astype(
        np.float32
    )


def force_features(spec: ObsSpec, tactile: np.ndarray) -> Float[np.ndarray, " f"]:
    """The 5 fingertip forces (first 3 of each 6-axis wrench) ``/ force_scale``, clipped to ``±force_clip``."""
    f = np.asarray(tactile, dtype=np.float32).reshape(spec.fingers, 6)[:, :3] / spec.force_scale
    return np.clip(f, -spec.force_clip, spec.force_clip).reshape(-1)


def assemble(spec: ObsSpec, history: list[np.ndarray], forces: np.ndarray, axis: str) -> Float[np.ndarray, " o"]:
    """Actor observation from ``history`` (given oldest first), the current forces and the target axis."""
    if len(history) != spec.history:
        raise ValueError(f"expected {spec.history} history steps, got {len(history)}")
    steps = history[::-1] if spec.newest_first else history
    axis_vec = np.asarray(AXES.get(axis, (0.0, 0.0, 0.0))[: spec.axis_dim], dtype=np.float32)
    return np.concatenate([*steps, forces, axis_vec]).astype(np.float32)


@dataclass
class Skill:
    """One loaded skill: its config and the student policy that serves it."""

    config: SkillConfig
    policy: StudentPolicy | ExpertMixture
    fast_path: bool = True
    """Serve through the numpy twin of the policy (``fastpath.py``); the torch policy stays the reference."""
    lower: np.ndarray = field(init=False)
    upper: np.ndarray = field(init=False)
    fast: FastStudent | FastMixture | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.config.joint_lower, dtype=np.float32)
        self.upper = np.asarray(self.config.joint_upper, dtype=np.float32)
        if self.fast_path:
            try:
                self.fast = fast_policy(self.policy)
            except TypeError as e:  # a layer the fast path does not know: serve with torch
                log.warning("skill %s served by torch: %s", self.config.skill, e)

    @classmethod
    def load(cls, skill: str, root: Path | None = None) -> Skill:
        policy, cfg = load_student_policy(skill, root)
        return cls(cfg, policy)

    def delta(self, obs_vec: Float[np.ndarray, " o"], stream: HandStream | None = None) -> Float[np.ndarray, " a"]:
        """Deterministic ``Δθ`` in [-1, 1] for one assembled observation (experts route by the stream's evidence)."""
        if self.fast is not None:
            if isinstance(self.fast, FastMixture) and stream is not None:
                out, stream.evidence = self.fast.step(obs_vec, stream.evidence)
            else:
                out = self.fast(obs_vec)
            return np.clip(out, -1.0, 1.0)
        with torch.inference_mode():
            o = torch.from_numpy(obs_vec).unsqueeze(0)
            if isinstance(self.policy, ExpertMixture) and stream is not None:
                acts, stream.evidence = self.policy.step(o, stream.evidence)
                out = acts[0].numpy()
            else:
                out = self.policy(o)[0].numpy()
        return np.clip(out, -1.0, 1.0)

    def integrate(self, prev_target: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """``q_t = clip(q_{t-1} + λ·Δθ, lower, upper)``."""
        return np.clip(prev_target + self.config.action_scale * delta, self.lower, self.upper)


def policy_view(obs: HandObservation) -> HandObservation:
    """``obs`` as the trained hand sees it: the other hand's observation mirrored (joints and deltas map to
    themselves, fingertip wrenches and the axis flip; ``services/common/mirror.py``)."""
    return obs if obs.side == TRAINED_SIDE else mirror_observation(obs)


def _axis(sk: Skill, axis: str) -> str:
    return sk.config.axes[0] if sk.config.axis_agnostic else axis


class HandStream:
    """Per-stream state: the side, the skill/axis engaged and the last ``history`` feature steps."""

    def __init__(self, history: int = 3) -> None:
        self.side: str | None = None
        self.key: tuple[str, str] | None = None
        self.steps: deque[np.ndarray] = deque(maxlen=history)
        self.evidence: Any = None
        """An expert skill's routing evidence since the stream (or its skill/axis) began."""
        self.count = 0

    def push(self, features: np.ndarray, key: tuple[str, str], history: int) -> list[np.ndarray]:
        """Append one step; a new stream or a new skill/axis refills the history with this step."""
        if self.key != key or self.steps.maxlen != history:
            self.steps = deque([features] * history, maxlen=history)
            self.key = key
            self.evidence = None
        else:
            self.steps.append(features)
        self.count += 1
        return list(self.steps)


class CopilotEngine:
    """All served skills; thread-safe (policies are read-only, each stream is owned by one call)."""

    def __init__(self, skills: dict[str, Skill]) -> None:
        if not skills:
            raise ValueError("no skills to serve")
        self.skills = skills
        self._lock = threading.Lock()
        self._open = 0

    @classmethod
    def from_checkpoints(cls, root: Path | None = None, names: list[str] | None = None) -> CopilotEngine:
        names = names or available_skills(root)
        return cls({n: Skill.load(n, root) for n in names})

    def skill(self, name: str, axis: str) -> Skill:
        """The skill called ``name``, checking that it serves ``axis``; ValidationError names the field."""
        sk = lookup(self.skills, name, "skill")  # UnknownNameError: a ValidationError on field "skill"
        if sk.config.axis_agnostic and (axis in AXES or axis in ("", "none")):
            return sk
        if axis not in sk.config.axes:
            raise ValidationError("axis", f"skill {name!r} serves axes {list(sk.config.axes)}, got {axis!r}")
        return sk

    def open_stream(self) -> HandStream:
        with self._lock:
            self._open += 1
            STREAMS.set(self._open)
        return HandStream()

    def close_stream(self, stream: HandStream) -> None:
        with self._lock:
            self._open -= 1
            STREAMS.set(self._open)

    def observe(self, stream: HandStream, obs: HandObservation) -> tuple[Skill, np.ndarray]:
        """Push ``obs`` into the stream's history; returns the skill and the assembled actor observation."""
        if stream.side is None:
            stream.side = obs.side
        elif stream.side != obs.side:
            raise ValidationError("side", f"this stream controls the {stream.side} hand, got {obs.side!r}")
        seen = policy_view(obs)
        sk = self.skill(seen.skill, seen.axis)
        spec = sk.config.obs
        history = stream.push(step_features(sk.config, seen), (seen.skill, _axis(sk, seen.axis)), spec.history)
        return sk, assemble(spec, history, force_features(spec, seen.tactile), _axis(sk, seen.axis))

    def step(self, stream: HandStream, obs: HandObservation) -> HandCommand:
        """One policy step on a stream: update its history, run the student, integrate the targets."""
        t0 = time.perf_counter()
        sk, obs_vec = self.observe(stream, obs)
        return self._command(sk, obs, obs_vec, t0, stream)

    def act(self, obs: HandObservation) -> HandCommand:
        """Stateless step: the history is this observation repeated."""
        t0 = time.perf_counter()
        seen = policy_view(obs)
        sk = self.skill(seen.skill, seen.axis)
        spec = sk.config.obs
        feats = step_features(sk.config, seen)
        vec = assemble(spec, [feats] * spec.history, force_features(spec, seen.tactile), _axis(sk, seen.axis))
        return self._command(sk, obs, vec, t0)

    def _command(
        self, sk: Skill, obs: HandObservation, obs_vec: np.ndarray, t0: float, stream: HandStream | None = None
    ) -> HandCommand:
        delta = sk.delta(obs_vec, stream)
        target = sk.integrate(obs.prev_target, delta)
        elapsed = time.perf_counter() - t0
        STEPS.labels(sk.config.skill).inc()
        STEP_SECONDS.observe(elapsed)
        return HandCommand(
            side=obs.side,
            target=target,
            delta=delta,
            step=obs.step,
            skill=sk.config.skill,
            checkpoint_id=sk.config.checkpoint_id,
            server_ms=elapsed * 1e3,
        )
