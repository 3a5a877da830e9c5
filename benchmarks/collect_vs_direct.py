"""Collection through the whole teleop path against the same expert run directly (DESIGN §12).

    .venv/bin/python benchmarks/collect_vs_direct.py [--tasks T ...] [--episodes N] [--seed S] [--json]

For each task: ``dexmode collect`` (the expert as a virtual operator: device protocol -> teleop gateway -> robot
gateway in teleop mode on the lockstep sim -> Redis; the stack started from the compose file, its pedal presses
sent, so IMCopilot takes the hand where the expert asks for it) and, on the same seeds, the expert rolled out
directly in the sim (``sim.tasks.rollout.run_expert``: no gateway, no safety layer, pedals ignored, so its own
fingers keep the hand). With ``--no-copilot`` collection also keeps the expert's fingers: then the two differ only
by the path. ``--no-feedback`` withholds the robot from the virtual operator after the start (it acts on the
world it predicts): the data-collection side of the paper's claim that operators need feedback. Prints success
rates and mean progress side by side, and the collection's wall time per episode.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

PAPER_TASKS = ("gear_assembling", "charger_plugging", "tube_rearranging", "apple_peeling")


def direct(task: str, seeds: list[int], copilot: bool) -> dict[str, float]:
    """The expert rolled out in the sim alone; one whose expert calls IMCopilot (peeling) reaches it on a loopback
    copilot server when ``copilot``, as ``dexmode sim expert`` does."""
    import contextlib

    from sim.tasks import task_class
    from sim.tasks.rollout import run_expert

    cls = task_class(task)
    with contextlib.ExitStack() as stack:
        if copilot and cls.calls_copilot:
            from services.copilot_server.server import serve_locally

            sim_task = cls(copilot_target=stack.enter_context(serve_locally()))
        else:
            sim_task = cls()
        results = [run_expert(sim_task, s) for s in seeds]
    n = len(results)
    return {"success_rate": sum(r.success for r in results) / n, "progress_mean": sum(r.progress for r in results) / n}


def collect(task: str, episodes: int, seed: int, copilot: bool, feedback: bool, out: Path) -> dict:
    flags = ["--copilot" if copilot else "--no-copilot", "--feedback" if feedback else "--no-feedback"]
    cmd = [sys.executable, "-m", "dexmode.cli", "collect", "--task", task, "--episodes", str(episodes),
           "--seed", str(seed), "--json", "--out", str(out / task), *flags]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"collect {task} failed: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["tabletop_pick", *PAPER_TASKS])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-copilot", action="store_true", help="collection keeps the expert's own fingers")
    parser.add_argument("--no-feedback", action="store_true", help="the virtual operator acts open loop")
    parser.add_argument("--out", type=Path, default=Path("out/bench/collect"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    seeds = list(range(args.seed, args.seed + args.episodes))
    rows = []
    for task in args.tasks:
        t0 = time.perf_counter()
        got = collect(task, args.episodes, args.seed, not args.no_copilot, not args.no_feedback, args.out)
        wall = time.perf_counter() - t0
        progress = sum(e["progress"] for e in got["episodes"]) / len(got["episodes"])
        ref = direct(task, seeds, not args.no_copilot)
        rows.append({"task": task, "episodes": args.episodes, "copilot": not args.no_copilot,
                     "feedback": not args.no_feedback,
                     "path_success_rate": got["success_rate"], "path_progress_mean": round(progress, 4),
                     "direct_success_rate": ref["success_rate"], "direct_progress_mean": round(ref["progress_mean"], 4),
                     "collect_wall_s_per_episode": round(wall / args.episodes, 1),
                     "ids": [e["id"] for e in got["episodes"]]})  # fmt: skip
        if not args.json:
            r = rows[-1]
            print(f"{task:18s} path {r['path_success_rate']:.0%} (progress {r['path_progress_mean']:.2f})  "
                  f"direct {r['direct_success_rate']:.0%} (progress {r['direct_progress_mean']:.2f})  "
                  f"{r['collect_wall_s_per_episode']} s/episode", flush=True)  # fmt: skip
    if args.json:
        print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
