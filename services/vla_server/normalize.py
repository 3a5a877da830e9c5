"""Normalisation of state, force, tactile and actions around the model (as openpi's Normalize transform).

The flow is learned in normalised units (unit noise matches unit-scale actions); the stats travel in the
checkpoint's ``config.json`` under ``extra.norm_stats`` so the server undoes exactly what training did.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb

# Floors keep constant dims (a resting arm, an untouched fingertip) from blowing up.
_STD_FLOOR = {"state": 0.05, "force": 0.5, "tactile": 0.2, "actions": 0.05}
_DIMS = {"state": emb.STATE_DIM, "force": emb.FORCE_DIM, "tactile": emb.TACTILE_DIM, "actions": emb.ACTION_DIM}


@dataclass(frozen=True)
class NormStats:
    """Per-dimension mean and std of each stream; ``x_norm = (x - mean) / std``."""

    mean: Mapping[str, np.ndarray]
    std: Mapping[str, np.ndarray]

    @classmethod
    def fit(cls, data: Mapping[str, np.ndarray]) -> NormStats:
        """Stats from ``{stream: [N, dim]}`` samples."""
        mean, std = {}, {}
        for name, dim in _DIMS.items():
            x = np.asarray(data[name], np.float64).reshape(-1, dim)
            mean[name] = x.mean(0).astype(np.float32)
            std[name] = np.maximum(x.std(0), _STD_FLOOR[name]).astype(np.float32)
        # The trigger stays in its own units ([0, 1] → [-1, 1]) so c > 0.5 keeps its meaning.
        mean["actions"][emb.TRIGGER], std["actions"][emb.TRIGGER] = 0.5, 0.5
        return cls(mean, std)

    @classmethod
    def identity(cls) -> NormStats:
        return cls(
            {k: np.zeros(d, np.float32) for k, d in _DIMS.items()},
            {k: np.ones(d, np.float32) for k, d in _DIMS.items()},
        )

    def normalize(self, name: str, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self.mean[name]) / self.std[name]).astype(np.float32)

    def unnormalize(self, name: str, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) * self.std[name] + self.mean[name]).astype(np.float32)

    def to_json(self) -> dict:
        return {
            "mean": {k: v.tolist() for k, v in self.mean.items()},
            "std": {k: v.tolist() for k, v in self.std.items()},
        }

    @classmethod
    def from_json(cls, doc: Mapping | None) -> NormStats:
        """Stats from a checkpoint's ``extra.norm_stats``; identity when absent (random-weight checkpoints)."""
        if not doc:
            return cls.identity()
        mean = {k: np.asarray(doc["mean"][k], np.float32) for k in _DIMS}
        std = {k: np.asarray(doc["std"][k], np.float32) for k in _DIMS}
        for k, d in _DIMS.items():
            if mean[k].shape != (d,) or std[k].shape != (d,) or (std[k] <= 0).any():
                raise ValueError(f"norm_stats.{k}: expected [{d}] mean and positive std")
        return cls(mean, std)


def load_norm_stats(checkpoint_dir: str | None) -> NormStats:
    """The stats stored beside a checkpoint, or identity when there is no checkpoint or none stored."""
    import json
    from pathlib import Path

    if not checkpoint_dir:
        return NormStats.identity()
    path = Path(checkpoint_dir) / "config.json"
    if not path.is_file():
        return NormStats.identity()
    return NormStats.from_json(json.loads(path.read_text()).get("extra", {}).get("norm_stats"))
