"""Training metrics: episode statistics from the env's extras, written to CSV and TensorBoard."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import torch


class EpisodeStats:
    """Accumulates per-iteration episode returns/lengths and the env's per-episode reward terms.

    The env reports finished episodes' terms in ``extras["episode"]`` (or ``extras["log"]``) as scalars or
    tensors; everything is averaged over the iteration.
    """

    def __init__(self) -> None:
        self._ret: torch.Tensor | None = None
        self._len: torch.Tensor | None = None
        self._done_ret: list[float] = []
        self._done_len: list[float] = []
        self._terms: dict[str, list[float]] = {}

    def add(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict[str, Any]) -> None:
        r = rewards.reshape(-1).float()
        if self._ret is None or self._len is None:
            self._ret, self._len = torch.zeros_like(r), torch.zeros_like(r)
        self._ret += r
        self._len += 1
        done = dones.reshape(-1) > 0
        if done.any():
            self._done_ret += self._ret[done].tolist()
            self._done_len += self._len[done].tolist()
            self._ret[done] = 0
            self._len[done] = 0
        for key in ("episode", "log"):
            for name, value in (extras.get(key) or {}).items():
                v = value.float().mean().item() if isinstance(value, torch.Tensor) else float(value)
                if math.isfinite(v):
                    self._terms.setdefault(name.strip("/").replace("/", "_"), []).append(v)

    def flush(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self._done_ret:
            out["episode_reward"] = sum(self._done_ret) / len(self._done_ret)
            out["episode_length"] = sum(self._done_len) / len(self._done_len)
            out["episodes"] = float(len(self._done_ret))
        for name, vals in self._terms.items():
            out[name] = sum(vals) / len(vals)
        self._done_ret, self._done_len, self._terms = [], [], {}
        return out


class MetricsLog:
    """Append-only CSV (columns grow as new keys appear; the file is rewritten then) plus TensorBoard."""

    def __init__(self, path: Path, tensorboard: bool = True, prefix: str = "") -> None:
        self.path = path
        self.prefix = prefix
        path.parent.mkdir(parents=True, exist_ok=True)
        self._rows: list[dict[str, Any]] = []
        if path.is_file():
            with path.open() as f:
                self._rows = list(csv.DictReader(f))
        self._fields: list[str] = list(self._rows[0].keys()) if self._rows else []
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(log_dir=str(path.parent / "tb"), flush_secs=30)
            except ImportError:  # tensorboard is optional; the CSV is the record
                self._tb = None

    def write(self, row: dict[str, Any]) -> None:
        row = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}
        new = [k for k in row if k not in self._fields]
        self._rows.append(row)
        if new or not self.path.is_file():
            self._fields += new
            with self.path.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self._fields)
                w.writeheader()
                w.writerows(self._rows)
        else:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._fields).writerow(row)
        if self._tb is not None:
            step = int(row.get("env_steps", len(self._rows)))
            for k, v in row.items():
                if isinstance(v, int | float) and k != "env_steps":
                    self._tb.add_scalar(f"{self.prefix}{k}", v, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
