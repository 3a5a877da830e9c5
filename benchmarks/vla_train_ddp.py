"""Training throughput of ``dexmode train vla``: samples/s of 1 process vs 2 processes (DDP, gloo on CPU).

    .venv/bin/python benchmarks/vla_train_ddp.py --preset tiny --batch-size 4 --steps 30 --json

Each process trains with ``--batch-size`` samples per step (2 processes: twice the global batch) and one
torch thread; samples/s counts from the second step (the first decodes the videos). It records a small
synthetic dataset into an embedded Redis and exports it unless ``--dataset`` is given. Budget (DESIGN
§10): 2 processes ≥ 1.6× one, where the machine has a core per process to spare.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BIN = Path(sys.executable).parent
BUDGET = 1.6


def make_dataset(out: Path, episodes: int, ticks: int) -> Path:
    from services.common.datasets import export_dataset
    from services.common.episode_log import EpisodeWriter
    from services.common.episode_log.synthetic import record_synthetic_episode
    from services.common.redis_conn import EmbeddedRedis

    with EmbeddedRedis() as server:
        ids = [f"bench-{uuid.uuid4().hex[:8]}" for _ in range(episodes)]
        for seed, eid in enumerate(ids):
            with EpisodeWriter(
                server.url, eid, task="synthetic_pick", instruction="pick up the red cube", seed=seed
            ) as w:
                record_synthetic_episode(w, eid, ticks, seed=seed, image_every=1)
        export_dataset(server.url, out, ids, progress=False)
    return out


def run(nproc: int, dataset: Path, out: Path, a: argparse.Namespace) -> dict:
    cmd = [str(BIN / "dexmode"), "train", "vla", "--dataset", str(dataset), "--preset", a.preset, "--out", str(out)]
    cmd += ["--steps", str(a.steps), "--batch-size", str(a.batch_size), "--save-every", str(a.steps)]
    cmd += ["--val-frac", "0", "--warmup-steps", "1", "--lr", "1e-4", "--json"]
    if nproc > 1:
        cmd = [str(BIN / "torchrun"), "--nproc-per-node", str(nproc), "--no-python", *cmd]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise SystemExit(done.stderr[-3000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--dataset", type=Path)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="vla-train-ddp-") as tmp:
        os.environ.setdefault("DEXMODE_DATA_DIR", str(Path(tmp) / "data"))
        dataset = a.dataset or make_dataset(Path(tmp) / "ds", episodes=3, ticks=120)
        one = run(1, dataset, Path(tmp) / "one", a)
        two = run(2, dataset, Path(tmp) / "two", a)
    speedup = two["samples_per_s"] / one["samples_per_s"]
    result = {
        "preset": a.preset, "batch_per_process": a.batch_size, "steps": a.steps, "cpus": os.cpu_count(),
        "samples_per_s_1proc": round(one["samples_per_s"], 2), "samples_per_s_2proc": round(two["samples_per_s"], 2),
        "speedup": round(speedup, 2), "budget": BUDGET, "within_budget": speedup >= BUDGET,
    }  # fmt: skip
    print(json.dumps(result) if a.json else "\n".join(f"{k}: {v}" for k, v in result.items()))


if __name__ == "__main__":
    main()
