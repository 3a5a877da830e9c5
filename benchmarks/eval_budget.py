"""The evaluation budget (DESIGN §15): wall time of N trials of one task on one checkpoint through the real stack.

    .venv/bin/python benchmarks/eval_budget.py [--task tabletop_pick] [--trials 20] [--checkpoint CK] [--json]

Runs ``dexmode eval vla`` as a user would (the compose stack started as local processes: robot gateway on the
lockstep MuJoCo backend, the VLA server with the checkpoint, the copilot server) and reports the wall time, per
trial and in all, against the budget: 20 trials of one task on one ``tiny`` checkpoint in <= 15 min.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

BUDGET_S = 15 * 60.0
BUDGET_TRIALS = 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="tabletop_pick")
    parser.add_argument("--trials", type=int, default=BUDGET_TRIALS)
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped demo checkpoint")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cmd = [sys.executable, "-m", "dexmode.cli", "eval", "vla", "--task", args.task, "--trials", str(args.trials),
           "--json", "--out", "out/bench/eval_budget"]  # fmt: skip
    if args.checkpoint:
        cmd += ["--checkpoint", str(args.checkpoint)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"eval failed: {done.stderr.strip().splitlines()[-1:]}")
    report = json.loads(done.stdout)
    scaled = wall * BUDGET_TRIALS / args.trials
    out = {"task": args.task, "trials": args.trials, "wall_s": round(wall, 1),
           "s_per_trial": round(wall / args.trials, 1), "success_rate": report["success_rate"],
           "budget_s_for_20": BUDGET_S, "projected_s_for_20": round(scaled, 1),
           "within_budget": scaled <= BUDGET_S}  # fmt: skip
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{args.trials} trials of {args.task}: {out['wall_s']} s ({out['s_per_trial']} s/trial, stack start "
              f"included); 20 trials ~ {out['projected_s_for_20']} s against {BUDGET_S:.0f} s; "
              f"success {report['success_rate']:.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
