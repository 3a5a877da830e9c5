"""``export_dataset``: logged episodes -> a LeRobotDataset v3.0 directory (DESIGN §13).

Steps: check ``--out``; finish a commit an earlier run left half done; select episodes (an unknown,
still-recording or camera-less one is skipped with a one-line reason, and the rest go on); plan (the
episodes an interrupted run had planned, then the newly selected ones not yet in the dataset); write
the missing parts (one per episode, under ``.export/parts``); assemble the dataset into
``.export/staging``; commit (move the staged files into place, ``info.json`` last); drop the parts;
mark the exported episodes (never the skipped ones). Nothing is ever deleted from the episode log.

The same episodes exported by the same runs give byte-identical files, and an export into a dataset
that already holds every selected episode changes nothing (it only marks them again).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from services.common import embodiment as emb
from services.common.datasets import features as ft
from services.common.datasets.assemble import assemble
from services.common.datasets.errors import ExportError
from services.common.datasets.parts import Part, load_part, part_dir, write_part
from services.common.datasets.tables import read_episodes
from services.common.episode_log import EpisodeReader
from services.common.episode_log.reader import EpisodeMeta
from services.common.episode_log.schema import STATUS_COMPLETE, STATUS_RECORDING
from services.common.errors import NotFoundError

STATE_DIR = ".export"
SHOWN_SKIPPED = 10
"""Skipped episodes named in the error when nothing is exportable; the rest are counted."""


@dataclass(frozen=True)
class ExportResult:
    """What an export did.

    Attributes:
        out: the dataset directory.
        added: episode ids appended by this run, in dataset order.
        already: selected episodes that were in the dataset before.
        total_episodes, total_frames: the dataset's size afterwards.
        frames_written: frames exported by this run (the parts it wrote).
        seconds: wall time of the run.
        skipped: episode id -> why it was not exported (one line), in selection order.
    """

    out: str
    added: list[str] = field(default_factory=list)
    already: list[str] = field(default_factory=list)
    total_episodes: int = 0
    total_frames: int = 0
    frames_written: int = 0
    seconds: float = 0.0
    skipped: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Selection:
    """What :func:`select_episodes` chose.

    Attributes:
        episodes: exportable episode id -> LeRobot task string, in start order (given ids: in the given order).
        skipped: episode id -> why it cannot be exported (one line), in the same order.
    """

    episodes: dict[str, str]
    skipped: dict[str, str]


def check_out_dir(out: Path) -> None:
    """``out`` must be absent, empty, one of our datasets, or an export in progress; else ExportError."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory")
    info_path = out / "meta" / "info.json"
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text())
        except ValueError:
            raise ExportError(f"--out {out}: meta/info.json is not valid JSON") from None
        if info.get("codebase_version") != ft.CODEBASE_VERSION or info.get("fps") != ft.FPS:
            raise ExportError(f"--out {out} is a dataset of another version or fps; export into a new directory")
        if set(info.get("features", {})) != set(ft.features()):
            raise ExportError(f"--out {out} is a dataset with other features; export into a new directory")
        return
    if (out / STATE_DIR).is_dir() or not any(out.iterdir()):
        return
    raise ExportError(f"--out {out} exists and is not a dataset (no meta/info.json); use a new or empty directory")


def select_episodes(
    reader: EpisodeReader,
    ids: Sequence[str] | None,
    task: str | None,
    unexported: bool,
    present: Collection[str] = (),
) -> Selection:
    """The episodes to export, and those skipped with a reason.

    Given ids, an unknown, still-recording or camera-less one is skipped; without ids, recording and
    unfinished episodes are passed over silently and complete camera-less ones are skipped. Episodes
    in ``present`` (already in the dataset) are not checked for cameras again.

    Raises:
        ExportError: nothing to export (one line, naming the skipped episodes).
    """
    explicit = bool(ids)
    chosen = list(dict.fromkeys(ids)) if ids else reader.list_episodes()
    episodes: dict[str, str] = {}
    skipped: dict[str, str] = {}
    for eid in chosen:
        meta = _metadata(reader, eid)
        if not explicit and (meta is None or meta.status != STATUS_COMPLETE):
            continue  # still recording, aborted, or deleted since listed
        if meta is not None and ((task and meta.task != task) or (unexported and meta.exported_at is not None)):
            continue
        reason = _problem(reader, eid, meta, cameras=eid not in present)
        if reason is not None:
            skipped[eid] = reason
        elif meta is not None:
            episodes[eid] = meta.instruction or meta.task or "unspecified"
    if not episodes and skipped:
        named = [f"{eid} ({why})" for eid, why in list(skipped.items())[:SHOWN_SKIPPED]]
        more = f", and {len(skipped) - SHOWN_SKIPPED} more" if len(skipped) > SHOWN_SKIPPED else ""
        raise ExportError(f"no episodes to export; skipped: {', '.join(named)}{more}")
    if not episodes:
        raise ExportError("no episodes match the selection (see `dexmode episodes list`)")
    return Selection(episodes, skipped)


def _metadata(reader: EpisodeReader, eid: str) -> EpisodeMeta | None:
    try:
        return reader.metadata(eid)
    except NotFoundError:
        return None


def _problem(reader: EpisodeReader, eid: str, meta: EpisodeMeta | None, *, cameras: bool = True) -> str | None:
    """Why the episode cannot be exported (one line), or None; ``meta`` None: it is not in the log."""
    if meta is None:
        return "not found in the episode log"
    if meta.status == STATUS_RECORDING:
        return "still recording"
    if not cameras:
        return None
    counts = reader.summary(eid).cameras  # images per camera, counted inside Redis
    missing = [cam for cam in emb.VLA_CAMERAS if not counts.get(cam)]
    if missing:
        return f"logged without {', '.join(missing)} (collect with `dexmode collect`, which logs the three VLA cameras)"
    return None


def export_dataset(
    url: str,
    out: Path,
    ids: Sequence[str] | None = None,
    *,
    task: str | None = None,
    unexported: bool = False,
    progress: bool | None = None,
) -> ExportResult:
    """Export the selected episodes into the dataset at ``out`` (created, or appended to).

    Args:
        url: Redis URL of the episode log.
        out: dataset directory.
        ids: episode ids; None or empty: every complete episode.
        task: only episodes of this task name.
        unexported: only episodes never marked exported.
        progress: show a progress bar over frames (None: when stderr is a terminal).

    Raises:
        ExportError: bad directory, nothing to export, or an episode that fails while written (one line).
            Episodes that cannot be exported are skipped (``ExportResult.skipped``) and the rest go on.
    """
    t0 = time.perf_counter()
    check_out_dir(out)
    state = out / STATE_DIR
    with EpisodeReader(url) as reader:
        _finish_commit(out, state)
        present = {r[ft.SOURCE_ID_COLUMN] for r in read_episodes(out)}
        selection = select_episodes(reader, ids, task, unexported, present)
        selected, skipped = selection.episodes, dict(selection.skipped)
        plan = _plan(reader, state, selected, present, skipped)
        parts, written = _parts(reader, state, plan, progress)
        if parts:
            _commit(out, state, assemble(out, _fresh(state / "staging"), parts))
        shutil.rmtree(state, ignore_errors=True)
        rows = read_episodes(out)
        location = str(out.resolve())
        for eid in dict.fromkeys([*plan, *selected]):
            reader.mark_exported(eid, location)
    return ExportResult(
        out=str(out),
        added=list(plan),
        already=[eid for eid in selected if eid in present],
        total_episodes=len(rows),
        total_frames=sum(int(r["length"]) for r in rows),
        frames_written=written,
        seconds=time.perf_counter() - t0,
        skipped=skipped,
    )


def _plan(
    reader: EpisodeReader, state: Path, selected: dict[str, str], present: set[str], skipped: dict[str, str]
) -> dict[str, str]:
    """Episodes to append: an interrupted run's plan first, then the new selection; saved for a resume.

    An episode of the earlier plan that cannot be exported now is dropped and added to ``skipped``.
    """
    path = state / "plan.json"
    earlier: dict[str, str] = json.loads(path.read_text()) if path.exists() else {}
    for eid in [e for e in earlier if e not in selected and e not in present]:
        reason = _problem(reader, eid, _metadata(reader, eid))
        if reason is not None:
            skipped[eid] = reason
            del earlier[eid]
    plan = {eid: t for eid, t in {**earlier, **selected}.items() if eid not in present}
    state.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(plan))
    return plan


def _parts(reader: EpisodeReader, state: Path, plan: dict[str, str], progress: bool | None) -> tuple[list[Part], int]:
    """The plan's parts: finished ones reloaded, the others written (with a progress bar over frames)."""
    from tqdm import tqdm

    root = state / "parts"
    found = {eid: load_part(part_dir(root, eid)) for eid in plan}
    todo = [eid for eid, p in found.items() if p is None]
    total = sum(reader.frame_count(eid) for eid in todo)
    written = 0
    with tqdm(
        total=total, unit="frame", desc="export", disable=(not progress) if progress is not None else None
    ) as bar:
        for eid in todo:
            found[eid] = write_part(reader, eid, plan[eid], root, bar.update)
            written += found[eid].length  # type: ignore[union-attr]
    return [p for p in found.values() if p is not None], written


def _commit(out: Path, state: Path, staged: list[str]) -> None:
    """Record the staged files, then move them into place (resumable by :func:`_finish_commit`)."""
    _atomic_write(state / "commit.json", json.dumps(staged))
    _finish_commit(out, state)


def _finish_commit(out: Path, state: Path) -> None:
    """Move the staged files of a recorded commit into place; drop the parts it made redundant."""
    path = state / "commit.json"
    if not path.exists():
        shutil.rmtree(state / "staging", ignore_errors=True)  # an assembly that did not finish
        return
    for rel in json.loads(path.read_text()):
        src = state / "staging" / rel
        if src.exists():
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, out / rel)
    for name in ("parts", "staging", "plan.json"):
        shutil.rmtree(state / name, ignore_errors=True) if name != "plan.json" else (state / name).unlink(
            missing_ok=True
        )
    path.unlink()


def _fresh(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
