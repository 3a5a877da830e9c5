"""Remake the demo checkpoint by the user's own pipeline: collect -> export -> train (DESIGN §12-14).

    .venv/bin/python scripts/make_demo_checkpoint.py --out out/demo_pipeline [--episodes 48] [--seed 1000] \
        [--steps 8000] [--preset mini] [--install] [--collect-only]

1. ``dexmode collect --task tabletop_pick``: the expert as a virtual operator through the teleop gateway and the
   robot gateway (lockstep sim), the three VLA cameras logged at 50 Hz. By default ``--no-copilot``: the expert's
   own fingers hold the object. With the pedal, IMCopilot's ``hold`` (trained palm-up on its stand) keeps the
   palm-down pick grasp in about 2 of 3 episodes (``benchmarks/collect_vs_direct.py``), which would cap a
   policy that calls it below the demo's 80 % bar; ``--copilot`` collects that way;
2. ``dexmode dataset export`` of the successful episodes into a LeRobotDataset v3.0;
3. ``dexmode train vla --preset mini`` on it, from scratch, on the CPU (``tiny``'s action expert is narrower
   than the action and cannot fit it: ``config.check_capacity``), with the views shifted by up to 4 px and
   0.02 rad of noise on the state (the reset's own noise on the joints the task never moves names each
   episode, and without it the policy learns that name: ``benchmarks/vla_state_reliance.py``).

Each step's command line and JSON answer go to ``--out/pipeline.json``; ``--install`` copies the final
checkpoint into ``services/vla_server/checkpoints/demo`` with that record and the collection seeds (which
``dexmode eval vla`` refuses as evaluation seeds). Every step resumes: collection goes on from
``collect.json`` (a rerun with more ``--episodes`` collects only the rest, at the next seeds), export is
idempotent, training continues with ``--resume`` (a larger ``--steps`` runs a new cosine from the last step).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "services/vla_server/checkpoints/demo"
TASK = "tabletop_pick"


def run(cmd: list[str], record: list[dict[str, Any]], json_out: bool = True) -> Any:
    """Run one `dexmode` step (its progress on stderr), record it and return its JSON answer."""
    t0 = time.perf_counter()
    print("$", " ".join(cmd), file=sys.stderr, flush=True)
    done = subprocess.run([str(ROOT / ".venv/bin/dexmode"), *cmd[1:]], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                          check=False)  # fmt: skip
    if done.returncode != 0:
        raise SystemExit(f"step failed ({done.returncode}): {' '.join(cmd)}")
    answer = json.loads(done.stdout) if json_out else done.stdout
    record.append({"command": " ".join(cmd), "seconds": round(time.perf_counter() - t0, 1)})
    return answer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo_pipeline"))
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--seed", type=int, default=1000, help="first collection seed (eval uses 5000+)")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the training step")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--random-shift", type=int, default=4, help="pixels each training view is shifted by")
    parser.add_argument("--state-noise", type=float, default=0.02, help="rad of noise on the training state")
    parser.add_argument("--copilot", action="store_true", help="send the expert's pedal (IMCopilot holds)")
    parser.add_argument("--install", action="store_true", help="copy the result over the shipped demo checkpoint")
    parser.add_argument("--collect-only", action="store_true", help="collect (the rest of) the episodes and stop")
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    steps: list[dict[str, Any]] = []
    collected = collect(args, out, steps)
    if args.collect_only:
        summary = {k: collected[k] for k in ("success_rate", "wall_s")}
        print(json.dumps(summary | {"episodes": len(collected["episodes"])}))
        return
    good = [e["id"] for e in collected["episodes"] if e["success"]]
    if not good:
        raise SystemExit("no successful episode to train on")
    episodes = [x for eid in good for x in ("--episodes", eid)]
    exported = run(["dexmode", "dataset", "export", "--out", str(out / "dataset"), *episodes, "--json"], steps)
    trained = run(["dexmode", "train", "vla", "--dataset", str(out / "dataset"), "--preset", args.preset, "--out",
                   str(out / "train"), "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--lr",
                   str(args.lr), "--random-shift", str(args.random_shift), "--state-noise", str(args.state_noise),
                   "--threads", str(args.threads), "--resume", "--json"], steps)  # fmt: skip
    seeds = [e["seed"] for e in collected["episodes"]]
    record = {"task": TASK, "steps": steps, "collect": {k: collected[k] for k in ("success_rate", "wall_s")},
              "collected_episodes": len(collected["episodes"]), "trained_on_episodes": len(good),
              "dataset": {k: exported.get(k) for k in ("total_episodes", "total_frames")}, "train": trained,
              "training_seeds": seeds}  # fmt: skip
    (out / "pipeline.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))
    if args.install:
        install(Path(trained["checkpoint"]), out, record)


def collect(args: argparse.Namespace, out: Path, steps: list[dict[str, Any]]) -> dict[str, Any]:
    """The demonstrations, collected in rounds: a rerun asking for more episodes collects only the rest.

    ``collect.json`` keeps every round's episodes and command; round k starts at the seed after the last one.
    """
    collect_json = out / "collect.json"
    collected: dict[str, Any] = {"episodes": [], "rounds": []}
    if collect_json.is_file():
        collected = json.loads(collect_json.read_text())
        if "pipeline_step" in collected:  # a single round, as recorded before rounds existed
            collected["rounds"] = [collected.pop("pipeline_step")]
    steps.extend(collected["rounds"])
    have = len(collected["episodes"])
    if have < args.episodes:
        answer = run(["dexmode", "collect", "--task", TASK, "--episodes", str(args.episodes - have), "--seed",
                      str(args.seed + have), "--json", "--out", str(out / "collect"),
                      "--copilot" if args.copilot else "--no-copilot"], steps)  # fmt: skip
        collected = {**answer, "episodes": collected["episodes"] + answer["episodes"],
                     "rounds": collected["rounds"] + [steps[-1]]}  # fmt: skip
        collected["wall_s"] = round(sum(r["seconds"] for r in collected["rounds"]), 1)
        collected["success_rate"] = sum(e["success"] for e in collected["episodes"]) / len(collected["episodes"])
        collect_json.write_text(json.dumps(collected, indent=2) + "\n")
    return collected


def install(checkpoint: Path, out: Path, record: dict[str, Any]) -> None:
    """The final checkpoint becomes the shipped demo: weights, config (with the pipeline), the run's curves."""
    if DEMO.exists():
        shutil.rmtree(DEMO)
    shutil.copytree(checkpoint, DEMO, ignore=shutil.ignore_patterns("trainer_state.pt"))
    config = json.loads((DEMO / "config.json").read_text())
    config.setdefault("extra", {}).update(pipeline=record["steps"], training_seeds=record["training_seeds"])
    (DEMO / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    for name in ("train.csv", "record.json"):
        shutil.copyfile(out / "train" / name, DEMO / name)
    (DEMO / "pipeline.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"installed {checkpoint} as {DEMO}", file=sys.stderr)


if __name__ == "__main__":
    main()
