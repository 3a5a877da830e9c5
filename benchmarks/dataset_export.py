"""Dataset export speed (DESIGN §13): real-time factor of ``dexmode dataset export`` for 3 cameras at 50 fps.

    .venv/bin/python benchmarks/dataset_export.py [--seconds S] [--json]

Records one synthetic episode of ``--seconds`` (default 30) at the control rate with the three VLA
cameras logged at every tick (224x224 JPEG, as collection episodes log them) into a private embedded
redis-server, then exports it into a fresh directory, twice (the first run also pays the imports).
The real-time factor is episode seconds / export wall seconds of the second run. Target: >= 5x.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from services.common import embodiment as emb
from services.common.datasets import export_dataset
from services.common.episode_log.synthetic import record_synthetic_episode
from services.common.redis_conn import EmbeddedRedis

TARGET = 5.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="episode length")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    ticks = int(args.seconds * emb.CONTROL_HZ)
    with EmbeddedRedis() as server, tempfile.TemporaryDirectory() as tmp:
        record_synthetic_episode(server.url, "bench-export", ticks, image_every=1, cameras=emb.VLA_CAMERAS)
        runs = []
        for i in range(2):
            t0 = time.perf_counter()
            export_dataset(server.url, Path(tmp) / f"ds{i}", ["bench-export"], progress=False)
            runs.append(time.perf_counter() - t0)
        size = sum(p.stat().st_size for p in (Path(tmp) / "ds1").rglob("*") if p.is_file())
    result = {
        "episode_s": ticks / emb.CONTROL_HZ,
        "cameras": len(emb.VLA_CAMERAS),
        "fps": emb.CONTROL_HZ,
        "export_s": round(runs[1], 3),
        "first_export_s": round(runs[0], 3),
        "realtime_factor": round(ticks / emb.CONTROL_HZ / runs[1], 2),
        "dataset_mb": round(size / 2**20, 2),
        "target": TARGET,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(
        f"exported {result['episode_s']:.0f} s (3 cameras at {emb.CONTROL_HZ} fps) in {result['export_s']} s: "
        f"{result['realtime_factor']}x real time (target >= {TARGET}x), {result['dataset_mb']} MB"
    )


if __name__ == "__main__":
    main()
