"""Sim benchmark figures (issue 3); same as ``dexmode sim bench --json``.

.venv/bin/python benchmarks/sim_bench.py [--quick]
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

if __name__ == "__main__":
    from sim.bench import run

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
