"""One episode, exported on its own into ``.export/parts/<key>/``: its frames, its videos and its statistics.

A part is written into a temporary directory and renamed into place when complete, so a part that
exists is whole; an interrupted export keeps its finished parts and redoes the rest. Part files hold
the columns that do not depend on the episode's place in the dataset (``episode_index``, ``index`` and
``task_index`` are added when the dataset is assembled).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.datasets import features as ft
from services.common.datasets import stats as st
from services.common.datasets.errors import ExportError
from services.common.datasets.video import EpisodeVideo, Image
from services.common.episode_log import EpisodeReader, ImageRecord


@dataclass(frozen=True)
class Part:
    """A finished part.

    Attributes:
        episode_id: the episode-log id.
        task: the LeRobot task string (the episode's instruction, else its task name).
        length: frames.
        path: the part's directory (``data.parquet``, ``<camera>.mp4``, ``part.json``).
        stats: feature -> statistics of the part's columns and videos.
    """

    episode_id: str
    task: str
    length: int
    path: Path
    stats: dict[str, st.Stats]


def part_dir(parts_root: Path, episode_id: str) -> Path:
    """Where the part of ``episode_id`` lives (ids are hashed: any id is a safe name)."""
    return parts_root / hashlib.sha1(episode_id.encode()).hexdigest()[:20]


def load_part(path: Path) -> Part | None:
    """The finished part at ``path``, or None when there is none."""
    try:
        meta = json.loads((path / "part.json").read_text())
    except (OSError, ValueError):
        return None
    stats = {k: st.from_json(v) for k, v in meta["stats"].items()}
    return Part(meta["episode_id"], meta["task"], int(meta["length"]), path, stats)


def write_part(
    reader: EpisodeReader, episode_id: str, task: str, parts_root: Path, on_frames: Callable[[int], None]
) -> Part:
    """Export one episode into its part directory; ``on_frames(n)`` is called as frames are done."""
    final = part_dir(parts_root, episode_id)
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    n = reader.frame_count(episode_id)
    if n == 0:
        raise ExportError(f"episode {episode_id!r} has no frames")
    columns = _Columns(n)
    cams = _Cameras(reader.images(episode_id), tmp, n, episode_id)
    done = 0
    for i, frame in enumerate(reader.frames(episode_id)):
        if i >= n:
            raise ExportError(f"episode {episode_id!r} grew while exporting (is it still recording?)")
        columns.set(i, frame)
        cams.step(frame.step, i)
        if (i + 1) % 50 == 0:
            on_frames(i + 1 - done)
            done = i + 1
    on_frames(n - done)
    if i + 1 != n:
        raise ExportError(f"episode {episode_id!r} lost frames while exporting")
    stats = {**columns.write(tmp / "data.parquet"), **cams.close()}
    meta = {"episode_id": episode_id, "task": task, "length": n, "stats": {k: st.to_json(v) for k, v in stats.items()}}
    (tmp / "part.json").write_text(json.dumps(meta, sort_keys=True))
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return Part(episode_id, task, n, final, stats)


class _Columns:
    """The episode's data columns, filled frame by frame (bit-for-bit copies of the logged arrays)."""

    def __init__(self, n: int) -> None:
        self.vectors = {key: np.empty((n, dim), np.float32) for key, (_, dim, _) in ft.VECTORS.items()}
        self.hand = np.empty((n, 2), np.int64)

    def set(self, i: int, frame: Any) -> None:
        for key, (attr, _, _) in ft.VECTORS.items():
            self.vectors[key][i] = getattr(frame, attr)
        self.hand[i] = (ft.HAND_SOURCE_CODES[frame.hand_source[0]], ft.HAND_SOURCE_CODES[frame.hand_source[1]])

    def write(self, path: Path) -> dict[str, st.Stats]:
        """Write ``data.parquet`` (features, ``timestamp``, ``frame_index``); returns their statistics."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        n = len(self.hand)
        frame_index = np.arange(n, dtype=np.int64)
        timestamp = (frame_index / ft.FPS).astype(np.float32)
        arrays: dict[str, np.ndarray] = {**self.vectors, ft.HAND_SOURCE_KEY: self.hand}
        cols = {k: pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1]) for k, v in arrays.items()}
        cols |= {"timestamp": pa.array(timestamp), "frame_index": pa.array(frame_index)}
        pq.write_table(pa.table(cols), path, compression="snappy")
        return {
            k: st.vector_stats(v) for k, v in {**arrays, "timestamp": timestamp, "frame_index": frame_index}.items()
        }


class _Cameras:
    """Feeds each VLA camera's video one frame per dataset frame, holding the latest image.

    Images arrive in (step, camera) order; the image used at a frame is the latest at or before its
    step (before a camera's first image, that first image). Each image is decoded once.
    """

    def __init__(self, images: Iterator[ImageRecord], tmp: Path, n: int, episode_id: str) -> None:
        self._images = images
        self._next = next(images, None)
        self._episode_id = episode_id
        self._videos = {cam: EpisodeVideo(tmp / f"{cam}.mp4", ft.FPS) for cam in ft.CAMERA_KEYS}
        self._fresh: dict[str, ImageRecord] = {}
        self._held: dict[str, Image] = {}
        self._waiting: dict[str, list[int]] = {cam: [] for cam in ft.CAMERA_KEYS}
        self._stats = {cam: st.ImageStats() for cam in ft.CAMERA_KEYS}
        self._sample = st.sample_indices(n)

    def step(self, step: int, index: int) -> None:
        while self._next is not None and self._next.step <= step:
            if self._next.camera in self._videos:
                self._fresh[self._next.camera] = self._next
            self._next = next(self._images, None)
        for cam in self._videos:
            if cam in self._fresh:
                self._hold(cam, self._fresh.pop(cam))
            if cam not in self._held:
                self._waiting[cam].append(index)
                continue
            self._emit(cam, index)

    def _hold(self, cam: str, record: ImageRecord) -> None:
        try:
            self._held[cam] = self._videos[cam].image(record.jpeg)
        except ValueError as exc:
            raise ExportError(f"episode {self._episode_id!r}, {cam} at step {record.step}: {exc}") from None
        for waiting in self._waiting[cam]:  # frames before the camera's first image show that image
            self._emit(cam, waiting)
        self._waiting[cam].clear()

    def _emit(self, cam: str, index: int) -> None:
        image = self._held[cam]
        self._videos[cam].write(image)
        if index in self._sample:
            self._stats[cam].update(image.rgb())

    def close(self) -> dict[str, st.Stats]:
        """Finish the videos; returns each video feature's statistics."""
        for video in self._videos.values():
            video.close()
        missing = [cam for cam in self._videos if cam not in self._held]
        if missing:
            raise ExportError(f"episode {self._episode_id!r} has no images from camera(s) {', '.join(missing)}")
        return {ft.CAMERA_KEYS[cam]: s.result() for cam, s in self._stats.items()}
