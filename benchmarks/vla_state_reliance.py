"""Does a checkpoint read the scene from its views, or the episode from its state?

    .venv/bin/python benchmarks/vla_state_reliance.py --dataset DIR [--checkpoint CK] [--frames 0,60,120]
        [--draws 4] [--json]

Every scene reset puts the robot at its home pose with a fresh 0.02 rad of noise on every joint. The joints the
task never moves (for ``tabletop_pick``: the left arm, the neck, the torso: see :func:`idle_joints`) carry a
constant random code that names the episode, and a small model trained on a few hundred episodes can learn the
demonstrated motion from that code instead of from the object it sees.

On the given frames of every episode, the checkpoint samples a chunk (seeded flow noise) from the frame's own
observation, and again with only those idle joints re-drawn from the reset's noise (the views, the moving
joints and the flow noise unchanged). It prints, in rad over the right arm's chunk:

- ``idle_redraw``: mean |chunk(re-drawn idle joints) − chunk(own state)|;
- ``across_episodes``: mean |chunk − another episode's chunk| at the same frame, the spread a real scene change
  makes.

- ``views_swapped`` / ``state_swapped``: the change when an episode's chunk is sampled with the next episode's
  views (own state), or with its state (own views).

A ratio ``idle_redraw / across_episodes`` near 1 means noise on joints that do not matter moves the arm as much as
a new scene does: the policy is reading the episode's code. A policy that looks at the scene has a ratio near 0,
and a ``views_swapped`` near ``across_episodes`` (where the object is decides where the arm goes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import embodiment as emb  # noqa: E402

RESET_NOISE = 0.02
"""The reset's joint noise (rad, uniform): ``sim.scenes.tabletop.reset_robot``."""


def idle_joints(state_std: np.ndarray) -> np.ndarray:
    """State indices ``tabletop_pick`` never moves: off the right arm and hand, and still over the data (a
    std at the normaliser's floor, 0.05 rad: only the reset's noise; the left fingers settle, so most are not)."""
    moving = np.zeros(emb.STATE_DIM, bool)
    moving[emb.RIGHT_ARM] = moving[emb.RIGHT_HAND] = True
    return np.flatnonzero(~moving & (state_std <= 0.06))


def main() -> int:
    from services.vla_server.model.checkpoint import load_checkpoint
    from services.vla_server.model.tokenizer import make_tokenizer
    from services.vla_server.normalize import load_norm_stats
    from services.vla_server.training.lerobot_data import LeRobotSource, TrainDataset
    from services.vla_server.training.recipe import Augment, collate

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--checkpoint", type=Path, default=Path("services/vla_server/checkpoints/demo"))
    p.add_argument("--frames", default="0,60,120", help="ticks of each episode to probe")
    p.add_argument("--draws", type=int, default=4, help="re-draws of the idle joints per frame")
    p.add_argument("--episodes", type=int, default=12, help="at most this many episodes")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint).eval()
    cfg = model.config
    norm = load_norm_stats(str(args.checkpoint))
    source = LeRobotSource(args.dataset)
    episodes = source.episodes()[: args.episodes]
    ds = TrainDataset(source, episodes, cfg, norm, make_tokenizer(cfg))
    starts = np.cumsum([0] + [e.length for e in episodes])
    frames = [int(f) for f in args.frames.split(",")]
    idle, rng = idle_joints(norm.std["state"]), np.random.default_rng(0)
    std = torch.from_numpy(norm.std["state"][idle])
    noise = torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(0))

    def chunk(inputs: object) -> np.ndarray:
        pred = model.sample_actions(inputs, noise=noise, num_steps=args.steps)
        return norm.unnormalize("actions", pred[0].numpy())[:, emb.RIGHT_ARM]

    redraw, across, views_swapped, state_swapped = [], [], [], []
    per_frame = {}
    for f in frames:
        marks = (len(redraw), len(across), len(views_swapped), len(state_swapped))
        own, inputs = [], []
        for e, ep in enumerate(episodes):
            if f >= ep.length:
                continue
            batch = collate([ds[int(starts[e]) + f]], cfg, 0, 0, Augment.none())
            base = chunk(batch.inputs)
            own.append(base)
            inputs.append(batch.inputs)
            for _ in range(args.draws):
                # the idle joints' mean over the data is the home pose: home + a new reset draw, normalised
                fresh = torch.from_numpy(rng.uniform(-RESET_NOISE, RESET_NOISE, len(idle)).astype(np.float32))
                state = batch.inputs.state.clone()
                state[0, idle] = fresh / std
                redraw.append(float(np.abs(chunk(dataclasses.replace(batch.inputs, state=state)) - base).mean()))
        across += [float(np.abs(a - b).mean()) for i, a in enumerate(own) for b in own[i + 1 :]]
        for i in range(len(inputs) - 1):  # episode i with the next one's views, then with its state
            a, b = inputs[i], inputs[i + 1]
            views_swapped.append(float(np.abs(chunk(dataclasses.replace(a, images=b.images)) - own[i]).mean()))
            state_swapped.append(float(np.abs(chunk(dataclasses.replace(a, state=b.state)) - own[i]).mean()))
        lists = (redraw, across, views_swapped, state_swapped)
        names = ("idle_redraw_rad", "across_episodes_rad", "views_swapped_rad", "state_swapped_rad")
        per_frame[f] = {n: round(float(np.mean(x[m:])), 4) for n, x, m in zip(names, lists, marks, strict=True)}
    res = {
        "idle_redraw_rad": round(float(np.mean(redraw)), 4),
        "across_episodes_rad": round(float(np.mean(across)), 4),
        "ratio": round(float(np.mean(redraw) / max(np.mean(across), 1e-9)), 3),
        "views_swapped_rad": round(float(np.mean(views_swapped)), 4),
        "state_swapped_rad": round(float(np.mean(state_swapped)), 4),
        "per_frame": per_frame,
        "idle_joints": [emb.JOINT_NAMES[i] for i in idle],
        "episodes": len(episodes),
        "frames": frames,
        "checkpoint": str(args.checkpoint),
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"right arm chunk, {len(episodes)} episodes, frames {frames}, checkpoint {args.checkpoint}")
        print(f"  idle joints re-drawn: {res['idle_redraw_rad']:.4f} rad")
        print(f"  another episode:      {res['across_episodes_rad']:.4f} rad")
        print(f"  ratio:                {res['ratio']:.3f}")
        print(f"  the next episode's views, own state: {res['views_swapped_rad']:.4f} rad")
        print(f"  the next episode's state, own views: {res['state_swapped_rad']:.4f} rad")
        print(f"  {'frame':>5} {'idle re-drawn':>13} {'another episode':>15} {'its views':>9} {'its state':>9}")
        for f, r in per_frame.items():
            print(f"  {f:5d} {r['idle_redraw_rad']:13.4f} {r['across_episodes_rad']:15.4f} "
                  f"{r['views_swapped_rad']:9.4f} {r['state_swapped_rad']:9.4f}")  # fmt: skip
        print(f"  idle joints ({len(idle)}): {', '.join(res['idle_joints'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
