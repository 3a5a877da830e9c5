"""Train the demo checkpoint: the ``tiny`` preset on scripted ``tabletop`` picks (issue 7, item 7).

    python -m services.vla_server.training.demo_checkpoint --episodes 36 --steps 1500 \
        --out services/vla_server/checkpoints/demo_tiny

Each demonstration is the ``tabletop_pick`` expert's reach, grasp and lift (``scripted.py``) with the IMCopilot trigger
raised while the hand holds the object. Samples are taken every ``image_every`` ticks: the three VLA
views, state, force and tactile at that tick, and the next ``H`` commanded actions as the target chunk
(the last action repeats past the end). While the trigger is up the right hand is the copilot's, so its
dimensions are masked out of the loss (DESIGN §6: the hand IMCopilot controlled is not imitated).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.common import embodiment as emb
from services.vla_server.normalize import NormStats


@dataclass
class DemoDataset:
    """Training samples, ``N`` of them, normalised except for the images."""

    images: torch.Tensor  # [N, V, 3, S, S] float16 in [-1, 1]
    tokens: torch.Tensor  # [N, L]
    token_mask: torch.Tensor  # [N, L]
    state: torch.Tensor  # [N, 63]
    force: torch.Tensor  # [N, 14]
    tactile: torch.Tensor  # [N, 60]
    actions: torch.Tensor  # [N, H, 64]
    hand_mask: torch.Tensor  # [N, H, 64]
    episode: np.ndarray  # [N] demo index


def collect(episodes: int, seed0: int, image_every: int, seconds: float) -> tuple[list, dict]:
    """Record scripted demos; returns them and a report (lift success, timing)."""
    from tqdm import tqdm

    from services.vla_server.training.scripted import record_demo
    from sim.simulator import Simulator

    sim = Simulator("tabletop")
    demos = []
    t0 = time.perf_counter()
    for i in tqdm(range(episodes), desc="scripted demos", unit="ep"):
        demos.append(record_demo(seed0 + i, seconds=seconds, image_every=image_every, sim=sim))
    report = {
        "episodes": episodes,
        "scripted_lift_success": float(np.mean([d.success for d in demos])),
        "targets": {t: sum(d.target == t for d in demos) for t in sorted({d.target for d in demos})},
        "collect_s": round(time.perf_counter() - t0, 1),
    }
    return demos, report


def build_dataset(demos: list, model_cfg, stats: NormStats) -> DemoDataset:  # type: ignore[no-untyped-def]
    from services.vla_server.model import make_tokenizer
    from services.vla_server.model.observation import preprocess_image
    from services.vla_server.model.tokenizer import encode_batch

    tok = make_tokenizer(model_cfg)
    size, horizon = model_cfg.vision.image_size, model_cfg.action_horizon
    rows: dict[str, list] = {k: [] for k in ("images", "state", "force", "tactile", "actions", "mask", "prompt", "ep")}
    for e, d in enumerate(demos):
        T = len(d.action)
        for k, views in sorted(d.images.items()):
            idx = np.minimum(np.arange(k, k + horizon), T - 1)
            chunk = d.action[idx]
            mask = np.ones_like(chunk)
            mask[chunk[:, emb.TRIGGER] > 0.5, emb.RIGHT_HAND] = 0.0
            rows["images"].append(torch.stack([preprocess_image(views[c], size) for c in emb.VLA_CAMERAS]).half())
            rows["state"].append(stats.normalize("state", d.state[k]))
            rows["force"].append(stats.normalize("force", d.force[k]))
            rows["tactile"].append(stats.normalize("tactile", d.tactile[k]))
            rows["actions"].append(stats.normalize("actions", chunk))
            rows["mask"].append(mask)
            rows["prompt"].append(d.instruction)
            rows["ep"].append(e)
    tokens, token_mask = encode_batch(tok, rows["prompt"])
    f = lambda k: torch.from_numpy(np.stack(rows[k]).astype(np.float32))  # noqa: E731
    return DemoDataset(
        images=torch.stack(rows["images"]),
        tokens=tokens,
        token_mask=token_mask,
        state=f("state"),
        force=f("force"),
        tactile=f("tactile"),
        actions=f("actions"),
        hand_mask=f("mask"),
        episode=np.array(rows["ep"]),
    )


def _batch(ds: DemoDataset, idx: torch.Tensor):  # type: ignore[no-untyped-def]
    from services.vla_server.model import ModelInputs

    inputs = ModelInputs(
        images=ds.images[idx].float(),
        image_masks=torch.ones(len(idx), ds.images.shape[1], dtype=torch.bool),
        tokens=ds.tokens[idx],
        token_mask=ds.token_mask[idx],
        state=ds.state[idx],
        force=ds.force[idx],
        tactile=ds.tactile[idx],
    )
    return inputs, ds.actions[idx], ds.hand_mask[idx]


def train(ds: DemoDataset, steps: int, batch_size: int, lr: float, seed: int, log_csv: Path, val_frac: float = 0.15):  # type: ignore[no-untyped-def]
    """AdamW with cosine decay on the flow-matching loss; returns the model and a report."""
    from tqdm import tqdm

    from services.vla_server.model import build_model

    torch.manual_seed(seed)
    model = build_model("tiny").train()
    n_ep = int(ds.episode.max()) + 1
    val_eps = set(range(n_ep - max(1, int(round(val_frac * n_ep))), n_ep))
    is_val = torch.from_numpy(np.isin(ds.episode, list(val_eps)))
    train_idx, val_idx = torch.nonzero(~is_val).flatten(), torch.nonzero(is_val).flatten()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=max(0.05, 2.0 / steps))
    log_csv.parent.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    with open(log_csv, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["step", "loss", "fm_loss", "lb_loss", "z_loss", "val_fm_loss", "lr", "elapsed_s"])
        bar = tqdm(range(1, steps + 1), desc="train tiny", unit="step")
        val = float("nan")
        for step in bar:
            idx = train_idx[torch.randint(len(train_idx), (batch_size,), generator=gen)]
            inputs, actions, mask = _batch(ds, idx)
            loss, m = model.compute_loss(inputs, actions, mask)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            if step % 100 == 0 or step == steps:
                val = evaluate_loss(model, ds, val_idx, batch_size)
                model.train()
            losses = [float(m.get(k, 0.0)) for k in ("loss", "fm_loss", "lb_loss", "z_loss")]
            elapsed = time.perf_counter() - t0
            writer.writerow(
                [step, *(f"{x:.5f}" for x in losses), f"{val:.5f}", f"{sched.get_last_lr()[0]:.2e}", f"{elapsed:.1f}"]
            )
            bar.set_postfix(loss=f"{float(m['fm_loss']):.3f}", val=f"{val:.3f}")
    report = {
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "train_samples": len(train_idx),
        "val_samples": len(val_idx),
        "final_val_fm_loss": round(val, 4),
        "train_s": round(time.perf_counter() - t0, 1),
    }
    return model.eval(), report


@torch.no_grad()
def evaluate_loss(model, ds: DemoDataset, idx: torch.Tensor, batch_size: int) -> float:  # type: ignore[no-untyped-def]
    """Mean flow-matching loss on ``idx`` with fixed noise and times (comparable across calls)."""
    model.eval()
    gen = torch.Generator().manual_seed(1234)
    total, n = 0.0, 0
    for start in range(0, len(idx), batch_size):
        sl = idx[start : start + batch_size]
        inputs, actions, mask = _batch(ds, sl)
        noise = torch.randn(actions.shape, generator=gen)
        t = torch.rand(len(sl), generator=gen) * 0.999 + 0.001
        _, m = model.compute_loss(inputs, actions, mask, noise=noise, time=t)
        total += float(m["fm_loss"]) * len(sl)
        n += len(sl)
    return total / max(n, 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=36)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=7.0)
    p.add_argument("--image-every", type=int, default=5)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("out/vla/demo_tiny"))  # the shipped one only when named
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    from services.vla_server.model import get_preset, save_checkpoint

    t0 = time.perf_counter()
    demos, collect_report = collect(args.episodes, 1000 + args.seed, args.image_every, args.seconds)
    print(json.dumps(collect_report))
    stats = NormStats.fit(
        {
            "state": np.concatenate([d.state for d in demos]),
            "force": np.concatenate([d.force for d in demos]),
            "tactile": np.concatenate([d.tactile for d in demos]),
            "actions": np.concatenate([d.action for d in demos]),
        }
    )
    ds = build_dataset(demos, get_preset("tiny"), stats)
    model, train_report = train(ds, args.steps, args.batch_size, args.lr, args.seed, args.out / "train_log.csv")
    report = {
        "trained_on": "scripted tabletop reach-grasp-lift (services/vla_server/training/scripted.py)",
        "command": "python -m services.vla_server.training.demo_checkpoint " + " ".join(argv or []),
        "collect": collect_report,
        "train": train_report,
        "total_s": round(time.perf_counter() - t0, 1),
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    save_checkpoint(model, args.out, extra={"norm_stats": stats.to_json(), "training": report})
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
