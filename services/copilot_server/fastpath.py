"""The served skill policies as plain float32 numpy: one ``Control`` step without torch's per-module overhead.

A copilot step is one 3-step-history observation through a few small MLPs (a router and one student: a
latent estimator and an action head, 256/128 wide). In torch each ``nn.Module`` call costs microseconds of
dispatch, about 22 calls a step, which is most of the step's time; here each layer is one ``x @ W + b`` on
contiguous float32 arrays. The weights are the loaded checkpoint's, copied once; the torch policy stays the
reference (``tests/copilot_server/test_fastpath.py`` checks they agree to 1e-5 on the shipped skills).

Supported layers are those our policies use (``nn.Linear``, ELU, tanh, ReLU); anything else raises at load, and
the engine then keeps the torch path.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from services.copilot_server.experts import ExpertMixture
from services.copilot_server.policy import StudentPolicy

Array = np.ndarray


def _elu(x: Array) -> Array:
    return np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))


_ACTIVATIONS: dict[type[nn.Module], Callable[[Array], Array]] = {
    nn.ELU: _elu,
    nn.Tanh: np.tanh,
    nn.ReLU: lambda x: np.maximum(x, 0.0),
}


class NumpyMLP:
    """A ``Sequential`` of Linear layers and activations, as ``(W [in, out], b, activation | None)`` steps."""

    def __init__(self, seq: nn.Sequential) -> None:
        self.layers: list[tuple[Array, Array, Callable[[Array], Array] | None]] = []
        for m in seq:
            if isinstance(m, nn.Linear):
                w = m.weight.detach().float().numpy().T.copy()
                b = (m.bias.detach().float().numpy() if m.bias is not None else np.zeros(w.shape[1])).astype(np.float32)
                self.layers.append((w, b, None))
            elif type(m) in _ACTIVATIONS and self.layers:
                if isinstance(m, nn.ELU) and m.alpha != 1.0:
                    raise TypeError("fast path: ELU with alpha != 1")
                w, b, _ = self.layers[-1]
                self.layers[-1] = (w, b, _ACTIVATIONS[type(m)])
            else:
                raise TypeError(f"fast path: unsupported layer {type(m).__name__}")

    def __call__(self, x: Array) -> Array:
        for w, b, act in self.layers:
            x = x @ w + b
            if act is not None:
                x = act(x)
        return x


class Normalizer:
    """rsl_rl's ``EmpiricalNormalization`` in eval: ``(x − mean) / (std + eps)``."""

    def __init__(self, module: nn.Module) -> None:
        buffers = dict(module.named_buffers())
        eps = float(getattr(module, "eps"))  # noqa: B009 (an nn.Module attribute mypy cannot see)
        self.mean = buffers["_mean"].detach().float().numpy().reshape(-1).copy()
        self.scale = (1.0 / (buffers["_std"].detach().float().numpy().reshape(-1) + eps)).astype(np.float32)

    def __call__(self, x: Array) -> Array:
        return (x - self.mean) * self.scale


class FastStudent:
    """``Δθ = head([norm(o) ‖ adapt(norm(o))])`` (``StudentPolicy.forward``) on ``[o]`` or ``[b, o]``."""

    def __init__(self, student: StudentPolicy) -> None:
        self.norm = Normalizer(student.obs_normalizer)
        self.adapt = NumpyMLP(student.adapt)
        self.head = NumpyMLP(student.head)

    def __call__(self, obs: Array) -> Array:
        x = self.norm(obs)
        return self.head(np.concatenate([x, self.adapt(x)], axis=-1))


class FastMixture:
    """``ExpertMixture``: the router's decayed log-probability evidence picks one student per step."""

    def __init__(self, mixture: ExpertMixture) -> None:
        self.decay = float(mixture.decay)
        self.norm = Normalizer(mixture.router_normalizer)
        self.router = NumpyMLP(mixture.router)
        self.experts = [FastStudent(e) for e in mixture.experts]  # type: ignore[arg-type]

    def evidence(self, obs: Array, prior: Array | None) -> Array:
        logits = self.router(self.norm(obs))
        top = logits.max(axis=-1, keepdims=True)
        logp = logits - top - np.log(np.exp(logits - top).sum(axis=-1, keepdims=True))
        return logp if prior is None else self.decay * prior + logp

    def step(self, obs: Array, prior: Array | None) -> tuple[Array, Array]:
        """One stream's step on ``[o]``: the routed expert's action and the updated evidence ``[k]``."""
        ev = self.evidence(obs, prior)
        return self.experts[int(ev.argmax())](obs), ev

    def __call__(self, obs: Array) -> Array:
        """``Act``: routed by this observation alone."""
        return self.experts[int(self.router(self.norm(obs)).argmax())](obs)


def fast_policy(policy: StudentPolicy | ExpertMixture) -> FastStudent | FastMixture:
    """The numpy twin of a loaded policy (TypeError when a layer is not supported)."""
    with torch.no_grad():
        return FastMixture(policy) if isinstance(policy, ExpertMixture) else FastStudent(policy)
