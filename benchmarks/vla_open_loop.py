"""Open-loop fit: how closely a checkpoint's sampled chunks follow the demonstrated ones, per joint group.

    .venv/bin/python benchmarks/vla_open_loop.py --dataset DIR [--checkpoint services/vla_server/checkpoints/demo]
        [--stride 10] [--steps 10] [--json]

On every ``stride``-th frame of a LeRobot dataset (``dexmode dataset export``), the checkpoint samples a chunk
(``steps`` Euler steps, seeded noise) from that frame's observation, and the chunk is compared with the
demonstrated one in raw units (rad): mean |predicted − demonstrated| over the chunk and over its first 10 steps,
against the demonstrated chunk's own motion (mean |x − mean over the chunk|). An error well above the motion
means the policy cannot tell where in the chunk the robot should go, whatever happens in closed loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import embodiment as emb  # noqa: E402

GROUPS = {
    "left_arm": emb.LEFT_ARM,
    "right_arm": emb.RIGHT_ARM,
    "left_hand": emb.LEFT_HAND,
    "right_hand": emb.RIGHT_HAND,
}


def main() -> int:
    from services.vla_server.model.checkpoint import load_checkpoint
    from services.vla_server.model.tokenizer import make_tokenizer
    from services.vla_server.normalize import load_norm_stats
    from services.vla_server.training.lerobot_data import LeRobotSource, TrainDataset
    from services.vla_server.training.recipe import collate

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--checkpoint", type=Path, default=Path("services/vla_server/checkpoints/demo"))
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint).eval()
    cfg = model.config
    norm = load_norm_stats(str(args.checkpoint))
    source = LeRobotSource(args.dataset)
    ds = TrainDataset(source, source.episodes(), cfg, norm, make_tokenizer(cfg), stride=args.stride)
    rows: dict[str, dict[str, list[float]]] = {g: {"chunk": [], "first10": [], "motion": []} for g in GROUPS}
    gen = torch.Generator().manual_seed(0)
    for i in range(len(ds)):
        batch = collate([ds[i]], cfg, 0, 0, False)
        noise = torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=gen)
        pred = model.sample_actions(batch.inputs, noise=noise, num_steps=args.steps)
        got = norm.unnormalize("actions", pred[0].numpy())
        want = norm.unnormalize("actions", batch.actions[0].numpy())
        for g, sl in GROUPS.items():
            rows[g]["chunk"].append(float(np.abs(got[:, sl] - want[:, sl]).mean()))
            rows[g]["first10"].append(float(np.abs(got[:10, sl] - want[:10, sl]).mean()))
            rows[g]["motion"].append(float(np.abs(want[:, sl] - want[:, sl].mean(0)).mean()))
    res = {g: {k: round(float(np.mean(v)), 4) for k, v in r.items()} for g, r in rows.items()}
    res["frames"] = len(ds)  # type: ignore[assignment]
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{len(ds)} frames of {args.dataset}, checkpoint {args.checkpoint}")
    print(f"{'group':11} {'|pred-demo| chunk':>18} {'first 10':>9} {'demo motion':>12}  (rad)")
    for g in GROUPS:
        r = res[g]
        print(f"{g:11} {r['chunk']:18.4f} {r['first10']:9.4f} {r['motion']:12.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
