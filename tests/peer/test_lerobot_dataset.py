"""Peer check: LeRobot 0.6.1 loads our export (marked ``peer``; runs only in its own environment).

Setup (LeRobot 0.6 needs Python 3.12):

    python3.12 -m venv /tmp/peer-ds && /tmp/peer-ds/bin/pip install "lerobot[dataset]==0.6.1" pytest
    /tmp/peer-ds/bin/python -m pytest -m peer -o addopts="" -p no:cacheprovider tests/peer/test_lerobot_dataset.py -s

The episodes are made and exported by our own environment (``.venv``, run as a subprocess: this file
with ``--make DIR``): two synthetic episodes in a private embedded Redis, one with the VLA cameras at
every tick and one with images every 10 ticks, exported with ``dexmode dataset export``; the logged
frames and the held JPEG images (decoded with PIL) are dumped to ``expected.npz`` beside the dataset.
The peer side opens the dataset with ``LeRobotDataset(repo_id, root=...)`` (no Hub access) and checks
every frame: state, force, tactile, action and hand sources equal bit for bit, timestamps and indices
exact, the task string, and each camera frame within a mean absolute error of 4 / 255 of its JPEG.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
OUR_PYTHON = ROOT / ".venv" / "bin" / "python"
VECTORS = ("observation.state", "observation.force", "observation.tactile", "action")
CAMERAS = ("head_left", "wrist_left", "wrist_right")
TICKS, IMAGE_EVERY = (120, 75), (1, 10)
MAX_MAE = 4.0

pytestmark = pytest.mark.peer


def make(out: Path) -> None:
    """Our side (``.venv``): record, export with the CLI, dump what LeRobot must read back."""
    sys.path.insert(0, str(ROOT))
    from services.common.episode_log import EpisodeReader, EpisodeWriter
    from services.common.episode_log.synthetic import record_synthetic_episode
    from services.common.redis_conn import EmbeddedRedis

    expected: dict[str, np.ndarray] = {}
    with EmbeddedRedis() as server:
        ids = [f"peer-{i}" for i in range(len(TICKS))]
        for i, (eid, ticks, every) in enumerate(zip(ids, TICKS, IMAGE_EVERY, strict=True)):
            with EpisodeWriter(server.url, eid, task="peer_task", instruction="pick the cube", seed=i) as w:
                record_synthetic_episode(w, eid, ticks, seed=i, image_every=every)
        cmd = [
            str(ROOT / ".venv/bin/dexmode"),
            "dataset",
            "export",
            "--out",
            str(out / "ds"),
            "--redis-url",
            server.url,
        ]
        subprocess.run([*cmd, "--episodes", ",".join(ids), "--json"], check=True, capture_output=True)
        with EpisodeReader(server.url) as reader:
            frames = [f for eid in ids for f in reader.frames(eid)]
            for attr, key in zip(("state", "force", "tactile", "action"), VECTORS, strict=True):
                expected[key] = np.stack([getattr(f, attr) for f in frames])
            codes = ("vla", "copilot", "teleop", "hold")
            expected["hand_source"] = np.array([[codes.index(s) for s in f.hand_source] for f in frames])
            for cam in CAMERAS:
                held = []
                for eid in ids:
                    images = {im.step: im.rgb() for im in reader.images(eid, cam)}
                    steps = sorted(images)
                    for f in reader.frames(eid):
                        held.append(images[max((s for s in steps if s <= f.step), default=steps[0])])
                expected[cam] = np.stack(held)
    np.savez(out / "expected.npz", **expected)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("peer-dataset")
    subprocess.run([str(OUR_PYTHON), __file__, "--make", str(out)], check=True, cwd=ROOT, timeout=600)
    return out


def test_lerobot_loads_our_export_and_reads_the_logged_frames(exported: Path) -> None:
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    expected = np.load(exported / "expected.npz")
    ds = LeRobotDataset("dexmode/peer", root=exported / "ds", return_uint8=True)
    assert ds.meta.fps == 50 and ds.num_episodes == len(TICKS) and ds.num_frames == sum(TICKS)
    assert sorted(ds.meta.video_keys) == sorted(f"observation.images.{c}" for c in CAMERAS)
    worst = {c: 0.0 for c in CAMERAS}
    for i in range(len(ds)):
        item = ds[i]
        for key in VECTORS:
            assert item[key].numpy().tobytes() == expected[key][i].tobytes(), (key, i)
        assert item["hand_source"].tolist() == expected["hand_source"][i].tolist()
        assert int(item["index"]) == i and item["task"] == "pick the cube"
        episode = 0 if i < TICKS[0] else 1
        assert int(item["episode_index"]) == episode
        frame_index = i - (0 if episode == 0 else TICKS[0])
        assert abs(float(item["timestamp"]) - frame_index / 50) < 1e-5
        for cam in CAMERAS:
            got = item[f"observation.images.{cam}"].numpy().transpose(1, 2, 0).astype(np.int16)
            mae = float(np.abs(got - expected[cam][i]).mean())
            worst[cam] = max(worst[cam], mae)
            assert mae < MAX_MAE, (cam, i, mae)
    print(json.dumps({"frames": len(ds), "worst_mae": worst}))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--make":
        make(Path(sys.argv[2]))
    else:
        sys.exit(pytest.main(["-m", "peer", "-o", "addopts=", "-s", __file__]))
