"""Assemble the dataset from what is already in ``--out`` and the new parts, into a staging tree.

Episodes are appended in order. Data and video files fill up as LeRobot's writer fills them: an
episode goes into the last file unless that would reach ``*_files_size_in_mb``, then into the next
file (``chunks_size`` files per chunk). Only files that change are staged: the last data and video
files (rewritten with the new episodes appended, packets and row groups copied as they are), new
files, the episodes-metadata files holding new episodes, and ``tasks.parquet``, ``stats.json`` and
``info.json``. One parquet row group per episode.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common.datasets import features as ft
from services.common.datasets import stats as st
from services.common.datasets import tables
from services.common.datasets.parts import Part
from services.common.datasets.video import concat, video_info

_MB = 1 << 20
Loc = tuple[int, int]


def _next(loc: Loc) -> Loc:
    chunk, file = loc
    return (chunk + 1, 0) if file == ft.CHUNKS_SIZE - 1 else (chunk, file + 1)


@dataclass
class _Files:
    """Places items one after the other into size-limited files; ``placed`` holds the new items per file."""

    loc: Loc
    size: int
    limit_mb: int
    existing: Loc | None
    frames: int = 0
    placed: dict[Loc, list[tuple[Part, int]]] = field(default_factory=dict)

    def place(self, part: Part, size: int) -> tuple[Loc, int]:
        """The file of ``part`` and the frames before it in that file."""
        if self.size > 0 and self.size + size >= self.limit_mb * _MB:
            self.loc, self.size, self.frames = _next(self.loc), 0, 0
        at = (self.loc, self.frames)
        self.placed.setdefault(self.loc, []).append((part, self.frames))
        self.size += size
        self.frames += part.length
        return at


def _files(out: Path, last: dict[str, Any] | None, key: str, path: str, limit_mb: int, **fmt: str) -> _Files:
    if last is None:
        return _Files((0, 0), 0, limit_mb, None)
    loc = (int(last[f"{key}/chunk_index"]), int(last[f"{key}/file_index"]))
    size = (out / path.format(chunk_index=loc[0], file_index=loc[1], **fmt)).stat().st_size
    frames = round(last[f"{key}/to_timestamp"] * ft.FPS) if key.startswith("videos/") else 0
    return _Files(loc, size, limit_mb, loc, frames)


def assemble(out: Path, staging: Path, parts: list[Part]) -> list[str]:
    """Stage the dataset with ``parts`` appended; returns the staged paths relative to the dataset root."""
    rows, tasks = tables.read_episodes(out), tables.read_tasks(out)
    last = rows[-1] if rows else None
    data = _files(out, last, "data", ft.DATA_PATH, ft.DATA_FILES_SIZE_IN_MB)
    videos = {
        cam: _files(out, last, f"videos/{key}", ft.VIDEO_PATH, ft.VIDEO_FILES_SIZE_IN_MB, video_key=key)
        for cam, key in ft.CAMERA_KEYS.items()
    }
    first_new, start = len(rows), (last["dataset_to_index"] if last else 0)
    for part in parts:
        if part.task not in tasks:
            tasks.append(part.task)
        row = _row(part, len(rows), start, tasks.index(part.task), data, videos)
        rows.append(row)
        start += part.length
    staged = _stage_data(out, staging, data, rows)
    for cam, files in videos.items():
        staged += _stage_videos(out, staging, ft.CAMERA_KEYS[cam], files)
    staged += tables.write_episodes(staging, rows, first_new)
    staged.append(tables.write_tasks(staging, tasks))
    staged.append(_write_json(staging, "meta/stats.json", _dataset_stats(rows)))
    staged.append(_write_json(staging, "meta/info.json", _info(rows, tasks)))  # last: it makes the dataset
    return staged


def _row(part: Part, index: int, start: int, task_index: int, data: _Files, videos: dict[str, _Files]) -> dict:
    n = part.length
    (chunk, file), _ = data.place(part, (part.path / "data.parquet").stat().st_size)
    row: dict[str, Any] = {"episode_index": index, "tasks": [part.task], "length": n}
    row |= {"data/chunk_index": chunk, "data/file_index": file}
    row |= {"dataset_from_index": start, "dataset_to_index": start + n}
    for cam, files in videos.items():
        (vchunk, vfile), before = files.place(part, (part.path / f"{cam}.mp4").stat().st_size)
        key = f"videos/{ft.CAMERA_KEYS[cam]}"
        row |= {f"{key}/chunk_index": vchunk, f"{key}/file_index": vfile}
        row |= {f"{key}/from_timestamp": before / ft.FPS, f"{key}/to_timestamp": (before + n) / ft.FPS}
    row[ft.SOURCE_ID_COLUMN] = part.episode_id
    row["_task_index"] = task_index  # for the data rows; not a column
    stats = dict(part.stats)
    stats["episode_index"] = st.vector_stats(np.full(n, index, np.int64))
    stats["index"] = st.vector_stats(np.arange(start, start + n, dtype=np.int64))
    stats["task_index"] = st.vector_stats(np.full(n, task_index, np.int64))
    for feature in ft.features():
        for name, value in st.to_json(stats[feature]).items():
            row[f"stats/{feature}/{name}"] = value
    return row


def _stage_data(out: Path, staging: Path, data: _Files, rows: list[dict]) -> list[str]:
    by_source = {row[ft.SOURCE_ID_COLUMN]: row for row in rows}
    staged = []
    for (chunk, file), placed in data.placed.items():
        rel = ft.DATA_PATH.format(chunk_index=chunk, file_index=file)
        base = out / rel if (chunk, file) == data.existing else None
        episodes = [(p, by_source[p.episode_id]) for p, _ in placed]
        tables.write_data(staging / rel, base, episodes)
        staged.append(rel)
    return staged


def _stage_videos(out: Path, staging: Path, key: str, files: _Files) -> list[str]:
    staged = []
    for (chunk, file), placed in files.placed.items():
        rel = ft.VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
        cam = key.removeprefix("observation.images.")
        inputs = ([out / rel] if (chunk, file) == files.existing else []) + [p.path / f"{cam}.mp4" for p, _ in placed]
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        concat(inputs, staging / rel)
        staged.append(rel)
    return staged


def _dataset_stats(rows: list[dict]) -> dict[str, Any]:
    out = {}
    for feature in ft.features():
        prefix = f"stats/{feature}/"
        parts = [st.from_json({k[len(prefix) :]: v for k, v in row.items() if k.startswith(prefix)}) for row in rows]
        out[feature] = st.to_json(st.aggregate(parts))
    return out


def _info(rows: list[dict], tasks: list[str]) -> dict[str, Any]:
    return {
        "codebase_version": ft.CODEBASE_VERSION,
        "fps": ft.FPS,
        "features": ft.features(video_info(ft.FPS)),
        "total_episodes": len(rows),
        "total_frames": sum(int(r["length"]) for r in rows),
        "total_tasks": len(tasks),
        "chunks_size": ft.CHUNKS_SIZE,
        "data_files_size_in_mb": ft.DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": ft.VIDEO_FILES_SIZE_IN_MB,
        "data_path": ft.DATA_PATH,
        "video_path": ft.VIDEO_PATH,
        "robot_type": ft.ROBOT_TYPE,
        "splits": {"train": f"0:{len(rows)}"},
    }


def _write_json(staging: Path, rel: str, value: Any) -> str:
    path = staging / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=4) + "\n")
    return rel
