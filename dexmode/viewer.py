"""``dexmode episodes view``: an episode as a Rerun recording (``.rrd``), from the log or from an exported dataset.

One timeline, ``step`` (control ticks), and ``time`` (seconds). Entities: ``cameras/<name>`` (every camera),
``state/<group>`` and ``command/<group>`` (joint positions and targets per group of the embodiment),
``force/arm_torque`` (14), ``tactile/<side>/<finger>`` (fingertip wrenches), ``trigger`` (c), ``hand_source/<side>``
(0 vla, 1 copilot, 2 teleop, 3 hold) and ``moe/expert_counts`` (the routing of each received chunk).
Open it with ``rerun FILE.rrd``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common import embodiment as emb

SOURCE_CODES = {name: i for i, name in enumerate(emb.HAND_SOURCES)}


@dataclass
class EpisodeView:
    """What a recording shows: per-tick arrays ``[T, ...]`` and camera frames by step."""

    name: str
    step: np.ndarray
    time: np.ndarray
    state: np.ndarray
    action: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    sources: np.ndarray
    """``[T, 2]`` hand-source codes (left, right)."""
    jpegs: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    """camera -> (step, JPEG) of the logged frames."""
    rgb: dict[str, np.ndarray] = field(default_factory=dict)
    """camera -> ``[T, H, W, 3]`` decoded frames (an exported dataset's videos)."""
    chunk_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    expert_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def from_log(reader: Any, episode_id: str) -> EpisodeView:
    """The episode ``episode_id`` of the log (an ``EpisodeReader``)."""
    from dexmode.report import load_series

    s = load_series(reader, episode_id)
    jpegs: dict[str, list[tuple[int, bytes]]] = {}
    for img in reader.images(episode_id):
        jpegs.setdefault(img.camera, []).append((img.step, img.jpeg))
    return EpisodeView(
        episode_id, s.step, s.t, s.state, s.action, s.force, s.tactile, s.sources, jpegs=jpegs,
        chunk_steps=s.chunk_steps, expert_counts=s.expert_counts,
    )  # fmt: skip


def from_dataset(root: str | Path, episode: int) -> EpisodeView:
    """Episode ``episode`` (its ``episode_index``) of a LeRobotDataset export."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    table = pq.read_table(root / "data").filter(pc.field("episode_index") == episode)  # every data file
    if table.num_rows == 0:
        raise LookupError(f"{root}: no episode {episode} (it has {info.get('total_episodes', 0)})")

    def col(name: str) -> np.ndarray:
        return np.asarray(table.column(name).to_pylist(), dtype=np.float32)

    meta = pq.read_table(root / "meta" / "episodes").filter(pc.field("episode_index") == episode).to_pylist()[0]
    rgb = {}
    for key, feat in info["features"].items():
        if feat.get("dtype") == "video":
            chunk, file = meta[f"videos/{key}/chunk_index"], meta[f"videos/{key}/file_index"]
            path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            rgb[key.rsplit(".", 1)[-1]] = _decode(path, float(meta[f"videos/{key}/from_timestamp"]), table.num_rows)
    return EpisodeView(
        f"{root.name}/episode-{episode}", np.asarray(table.column("frame_index").to_pylist()),
        col("timestamp"), col("observation.state"), col("action"), col("observation.force"),
        col("observation.tactile"), np.asarray(table.column("hand_source").to_pylist()), rgb=rgb,
    )  # fmt: skip


def _decode(path: Path, start_s: float, n: int) -> np.ndarray:
    """``n`` frames ``[n, H, W, 3]`` of ``path`` from ``start_s`` (an episode's slice of a shared file)."""
    import av

    frames: list[np.ndarray] = []
    with av.open(str(path)) as box:
        stream = box.streams.video[0]
        for frame in box.decode(stream):
            if frame.time is not None and frame.time + 1e-4 >= start_s:
                frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == n:
                    break
    return np.stack(frames)


def write_recording(view: EpisodeView, path: str | Path) -> Path:
    """Write ``view`` as a Rerun recording at ``path``; returns the path."""
    import rerun as rr

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("dexmode", recording_id=view.name)
    rec.save(str(out))
    times = [rr.TimeColumn("step", sequence=view.step), rr.TimeColumn("time", duration=view.time)]

    def scalars(entity: str, values: np.ndarray) -> None:
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values.astype(np.float64)))

    for group, sl in emb.GROUPS.items():
        scalars(f"state/{group}", view.state[:, sl])
        scalars(f"command/{group}", view.action[:, sl])
    scalars("force/arm_torque", view.force)
    for side in emb.SIDES:
        for finger in emb.FINGERS:
            scalars(f"tactile/{side}/{finger}", view.tactile[:, emb.tactile_slice(side, finger)])
        scalars(f"hand_source/{side}", view.sources[:, emb.SIDES.index(side) : emb.SIDES.index(side) + 1])
    scalars("trigger", view.action[:, emb.TRIGGER : emb.TRIGGER + 1])
    if view.expert_counts.size:
        chunk_times = [rr.TimeColumn("step", sequence=view.chunk_steps)]
        rec.send_columns(
            "moe/expert_counts", indexes=chunk_times, columns=rr.Scalars.columns(scalars=view.expert_counts)
        )
    for camera, shots in view.jpegs.items():
        for step, jpeg in shots:
            rec.set_time("step", sequence=int(step))
            rec.log(f"cameras/{camera}", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
    for camera, frames in view.rgb.items():
        for step, frame in zip(view.step, frames, strict=False):
            rec.set_time("step", sequence=int(step))
            rec.log(f"cameras/{camera}", rr.Image(frame))
    rec.flush()
    rec.disconnect()
    return out
