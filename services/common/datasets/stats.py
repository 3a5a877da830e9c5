"""Feature statistics in LeRobot's layout: min, max, mean, std, count and the quantiles q01 ... q99.

Per episode, vectors get exact statistics over all frames (``numpy.quantile``, linear). Videos get
per-channel statistics in [0, 1] with shape ``[3, 1, 1]`` over a sample of the episode's frames (the
number LeRobot samples: 100 frames, more for long episodes), exact from a 256-bin histogram.
Dataset statistics aggregate the episodes as LeRobot does: min/max of the parts, count-weighted mean,
the pooled variance, and count-weighted quantiles.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
Stats = dict[str, np.ndarray]


def vector_stats(values: np.ndarray) -> Stats:
    """Statistics of ``[N]`` or ``[N, D]`` values over the frames; every entry ``[D]`` (``[1]`` for scalars)."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out: Stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0), strict=True):
        out[key] = q
    return out


def sample_count(n_frames: int) -> int:
    """How many frames of an ``n_frames`` episode the image statistics look at (LeRobot's heuristic)."""
    return max(min(100, n_frames), min(int(n_frames**0.75), 10_000))


def sample_indices(n_frames: int) -> set[int]:
    """The frame indices the image statistics look at: evenly spread, first and last included."""
    return {int(i) for i in np.round(np.linspace(0, n_frames - 1, sample_count(n_frames)))}


class ImageStats:
    """Per-channel statistics of uint8 RGB frames, from one 256-bin histogram per channel."""

    def __init__(self) -> None:
        self._hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def update(self, rgb: np.ndarray) -> None:
        """Add one ``[H, W, 3]`` uint8 frame."""
        flat = rgb.reshape(-1, 3)
        for c in range(3):
            self._hist[c] += np.bincount(flat[:, c], minlength=256)
        self.frames += 1

    def result(self) -> Stats:
        """Statistics in [0, 1], each ``[3, 1, 1]``; ``count`` is the number of frames seen."""
        levels = np.arange(256, dtype=np.float64)
        total = self._hist.sum(axis=1)
        mean = self._hist @ levels / total
        var = self._hist @ levels**2 / total - mean**2
        cdf = np.cumsum(self._hist, axis=1)
        present = self._hist > 0
        out: Stats = {
            "min": present.argmax(axis=1).astype(np.float64),
            "max": (255 - present[:, ::-1].argmax(axis=1)).astype(np.float64),
            "mean": mean,
            "std": np.sqrt(np.maximum(var, 0.0)),
        }
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            out[key] = np.array([np.searchsorted(cdf[c], q * total[c]) for c in range(3)], dtype=np.float64)
        out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in out.items()}
        out["count"] = np.array([self.frames], dtype=np.int64)
        return out


def aggregate(parts: Sequence[Stats]) -> Stats:
    """Statistics of the union of the parts (LeRobot's ``aggregate_stats`` for one feature)."""
    counts = np.array([int(p["count"][0]) for p in parts], dtype=np.float64)
    total = counts.sum()
    means = np.stack([p["mean"] for p in parts])
    w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
    mean = (means * w).sum(axis=0) / total
    var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(axis=0) / total
    out: Stats = {
        "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
        "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(total)], dtype=np.int64),
    }
    for key in QUANTILE_KEYS:
        out[key] = (np.stack([p[key] for p in parts]) * w).sum(axis=0) / total
    return out


def to_json(stats: Stats) -> dict[str, list]:
    """Plain lists (floats, ints) for ``stats.json`` and the episodes parquet, always in ``STAT_KEYS`` order."""
    return {k: stats[k].tolist() for k in STAT_KEYS}


def from_json(data: dict[str, list]) -> Stats:
    return {k: np.asarray(v, dtype=np.int64 if k == "count" else np.float64) for k, v in data.items()}
