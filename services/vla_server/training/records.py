"""What a training run writes: checkpoints (with lineage), ``train.csv``, ``record.json``; the dataset fingerprint.

Layout under ``--out``::

    train.csv                       step, loss, val_loss, lr, samples_per_s (one row per logged step)
    record.json                     the command, the arguments, the dataset, the result
    checkpoints/step-0000020/       model.safetensors + config.json (servable) + trainer_state.pt (resume)

A checkpoint's ``config.json`` ``extra`` holds ``norm_stats`` (what serving undoes), ``dataset``
(path and fingerprint), ``lineage`` (the command, the parent checkpoint, the run it resumed) and
``training`` (step, ablation, seed, world size).
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import torch

CSV_COLUMNS = ("step", "loss", "val_loss", "lr", "samples_per_s")
TRAINER_STATE = "trainer_state.pt"


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 of ``meta/info.json`` and of each data file's bytes, and each video's path and size (short hex)."""
    root = Path(root)
    h = hashlib.sha256((root / "meta/info.json").read_bytes())
    for path in sorted((root / "data").rglob("*.parquet")):
        h.update(str(path.relative_to(root)).encode())
        h.update(hashlib.sha256(path.read_bytes()).digest())
    for path in sorted((root / "videos").rglob("*.mp4")) if (root / "videos").is_dir() else []:
        h.update(f"{path.relative_to(root)}:{path.stat().st_size}".encode())
    return h.hexdigest()[:16]


def checkpoint_dir(out: Path, step: int) -> Path:
    return out / "checkpoints" / f"step-{step:07d}"


def latest_checkpoint(out: Path) -> Path | None:
    """The highest-step checkpoint under ``out`` that has its trainer state (a complete one)."""
    found = sorted(p for p in (out / "checkpoints").glob("step-*") if (p / TRAINER_STATE).is_file())
    return found[-1] if found else None


def save(
    out: Path,
    step: int,
    model: Any,
    extra: dict[str, Any],
    trainer_state: dict[str, Any],
    keep: int,
    tokenizer: str | None,
) -> Path:
    """Write a checkpoint (weights + config first, trainer state last: its presence marks it complete)."""
    from services.vla_server.model.checkpoint import save_checkpoint
    from services.vla_server.model.hub_import import copy_tokenizer

    path = checkpoint_dir(out, step)
    path.mkdir(parents=True, exist_ok=True)
    record = copy_tokenizer(Path(tokenizer) if tokenizer else None, path)  # the tokenizer it was trained with
    save_checkpoint(model, path, extra={**extra, "tokenizer": record})
    torch.save(trainer_state, path / (TRAINER_STATE + ".tmp"))
    (path / (TRAINER_STATE + ".tmp")).replace(path / TRAINER_STATE)
    done = sorted(p for p in (out / "checkpoints").glob("step-*") if (p / TRAINER_STATE).is_file())
    for old in done[: max(0, len(done) - keep)]:
        shutil.rmtree(old, ignore_errors=True)
    return path


class CsvLog:
    """``train.csv``, appended to (a resumed run keeps the rows up to its step and continues)."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        rows: list[list[str]] = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as fh:
                rows = [r for r in list(csv.reader(fh))[1:] if r and int(r[0]) <= resume_step]
        self._fh = open(path, "w", newline="")  # noqa: SIM115  # closed by close()
        self._w = csv.writer(self._fh)
        self._w.writerow(CSV_COLUMNS)
        self._w.writerows(rows)
        self._fh.flush()

    def row(self, step: int, loss: float, val_loss: float | None, lr: float, samples_per_s: float) -> None:
        val = "" if val_loss is None else f"{val_loss:.6f}"
        self._w.writerow([step, f"{loss:.6f}", val, f"{lr:.6e}", f"{samples_per_s:.2f}"])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def write_record(out: Path, record: dict[str, Any]) -> None:
    path = out / "record.json"
    path.write_text(json.dumps(record, indent=2, sort_keys=True, default=str))
