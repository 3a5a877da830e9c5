"""``dexmode dataset export``: Redis episodes -> LeRobotDataset v3.0, checked against the episode log itself."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pytest.importorskip("av")
import pyarrow.parquet as pq  # noqa: E402

from services.common import embodiment as emb  # noqa: E402
from services.common.datasets import ExportError, export_dataset  # noqa: E402
from services.common.datasets import export as export_mod  # noqa: E402
from services.common.datasets import features as ft  # noqa: E402
from services.common.datasets import parts as parts_mod  # noqa: E402
from services.common.datasets.video import decode  # noqa: E402
from services.common.episode_log import EpisodeReader, EpisodeWriter  # noqa: E402
from services.common.episode_log.schema import INDEX_KEY, episode_keys  # noqa: E402
from services.common.episode_log.synthetic import record_synthetic_episode  # noqa: E402
from services.common.redis_conn import connect  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TICKS = (120, 90)


@pytest.fixture
def episodes(redis_url: str) -> Iterator[tuple[str, list[str]]]:
    """Two synthetic episodes of a task of their own: images at every tick, and every 10 ticks from tick 3."""
    task = f"task-{uuid.uuid4().hex[:8]}"
    ids = [f"ds-{uuid.uuid4().hex[:10]}" for _ in TICKS]
    _record(redis_url, ids[0], task, TICKS[0], image_every=1)
    _record(redis_url, ids[1], task, TICKS[1], image_every=10, seed=1)
    yield task, ids
    _delete(redis_url, ids)


@pytest.fixture
def bad(redis_url: str, episodes: tuple[str, list[str]]) -> Iterator[dict[str, str]]:
    """Episodes of the same task that cannot be exported: kind -> id (the recording one's writer left open)."""
    task, _ = episodes
    ids = {kind: f"ds-{kind}-{uuid.uuid4().hex[:8]}" for kind in ("unknown", "recording", "head_only", "no_images")}
    writer = EpisodeWriter(redis_url, ids["recording"], task=task, instruction=f"do {task}")
    record_synthetic_episode(writer, ids["recording"], 20, image_every=1)  # flushed, still recording
    _record(redis_url, ids["head_only"], task, 30, image_every=1, cameras=("head_left",))
    _record(redis_url, ids["no_images"], task, 30, image_every=1, cameras=())
    yield ids
    writer.close()
    _delete(redis_url, list(ids.values()))


def _record(
    url: str,
    eid: str,
    task: str,
    ticks: int,
    image_every: int,
    seed: int = 0,
    cameras: tuple[str, ...] = emb.VLA_CAMERAS,
) -> None:
    with EpisodeWriter(url, eid, task=task, instruction=f"do {task}", seed=seed) as w:
        record_synthetic_episode(w, eid, ticks, seed=seed, image_every=image_every, cameras=cameras)


def _delete(url: str, ids: list[str]) -> None:
    client = connect(url)
    for eid in ids:
        client.delete(*episode_keys(eid))
        client.zrem(INDEX_KEY, eid)
    client.close()


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()
    }


def _episodes_meta(root: Path) -> list[dict]:
    return pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()


def test_parquet_frames_equal_the_log_exactly(redis_url, episodes, tmp_path):
    _, ids = episodes
    result = export_dataset(redis_url, tmp_path / "ds", ids, progress=False)
    assert result.added == ids and result.total_frames == sum(TICKS)
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet")
    assert data.column_names == ft.data_keys()
    assert pq.ParquetFile(tmp_path / "ds/data/chunk-000/file-000.parquet").num_row_groups == 2
    cols = {k: np.asarray(data.column(k).to_pylist()) for k in data.column_names}
    start = 0
    with EpisodeReader(redis_url) as reader:
        for index, eid in enumerate(ids):
            frames = list(reader.frames(eid))
            rows = slice(start, start + len(frames))
            for key, (attr, _, _) in ft.VECTORS.items():
                got = cols[key][rows].astype(np.float32)
                assert got.tobytes() == np.stack([getattr(f, attr) for f in frames]).tobytes(), key
            codes = [[emb.HAND_SOURCES.index(s) for s in f.hand_source] for f in frames]
            assert cols["hand_source"][rows].tolist() == codes
            assert cols["frame_index"][rows].tolist() == list(range(len(frames)))
            assert np.allclose(cols["timestamp"][rows], np.arange(len(frames)) / ft.FPS, atol=1e-6)
            assert set(cols["episode_index"][rows]) == {index} and set(cols["task_index"][rows]) == {0}
            start += len(frames)
    assert cols["index"].tolist() == list(range(sum(TICKS)))


def test_videos_match_the_jpegs_held_at_the_control_rate(redis_url, episodes, tmp_path):
    _, ids = episodes
    export_dataset(redis_url, tmp_path / "ds", ids, progress=False)
    meta = _episodes_meta(tmp_path / "ds")
    with EpisodeReader(redis_url) as reader:
        for cam, key in ft.CAMERA_KEYS.items():
            decoded = decode(tmp_path / f"ds/videos/{key}/chunk-000/file-000.mp4")
            assert len(decoded) == sum(TICKS)
            assert np.allclose([t for t, _ in decoded], np.arange(sum(TICKS)) / ft.FPS, atol=1e-6)
            for eid, row in zip(ids, meta, strict=True):
                first = round(row[f"videos/{key}/from_timestamp"] * ft.FPS)
                images = {im.step: im.rgb() for im in reader.images(eid, cam)}
                steps = sorted(images)
                for i, frame in enumerate(reader.frames(eid)):
                    held = max((s for s in steps if s <= frame.step), default=steps[0])
                    err = np.abs(decoded[first + i][1].astype(np.int16) - images[held]).mean()
                    assert err < 4.0, (cam, eid, i, err)


def test_meta_and_stats_agree_with_the_data(redis_url, episodes, tmp_path):
    task, ids = episodes
    export_dataset(redis_url, tmp_path / "ds", ids, progress=False)
    root = tmp_path / "ds"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == ft.FPS == emb.CONTROL_HZ
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, sum(TICKS), 1)
    assert info["features"]["observation.state"]["names"] == list(emb.JOINT_NAMES)
    assert info["features"]["action"]["shape"] == [emb.ACTION_DIM]
    assert info["features"]["observation.images.wrist_left"]["info"]["video.codec"] == "h264"
    assert info["splits"] == {"train": "0:2"}
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": f"do {task}"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    meta = _episodes_meta(root)
    assert [(r["episode_index"], r["length"], r["tasks"]) for r in meta] == [
        (0, TICKS[0], [f"do {task}"]),
        (1, TICKS[1], [f"do {task}"]),
    ]
    assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in meta] == [(0, TICKS[0]), (TICKS[0], sum(TICKS))]
    assert [r[ft.SOURCE_ID_COLUMN] for r in meta] == ids
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    stats = json.loads((root / "meta/stats.json").read_text())
    for key in ft.data_keys():
        values = np.asarray(data.column(key).to_pylist(), dtype=np.float64).reshape(sum(TICKS), -1)
        s = stats[key]
        assert s["count"] == [sum(TICKS)]
        assert np.array_equal(s["min"], values.min(0)) and np.array_equal(s["max"], values.max(0)), key
        assert np.allclose(s["mean"], values.mean(0), atol=1e-9) and np.allclose(s["std"], values.std(0), atol=1e-9)
        first = values[: TICKS[0]]
        assert np.allclose(meta[0][f"stats/{key}/q50"], np.quantile(first, 0.5, axis=0)), key
        assert np.allclose(meta[0][f"stats/{key}/q99"], np.quantile(first, 0.99, axis=0)), key
    for key in ft.CAMERA_KEYS.values():
        s = {k: np.asarray(v) for k, v in stats[key].items()}
        assert s["mean"].shape == (3, 1, 1) and 0.0 <= s["min"].min() <= s["max"].max() <= 1.0
        assert (s["q01"] <= s["q50"]).all() and (s["q50"] <= s["q99"]).all()


def test_export_is_idempotent_and_append_equals_one_run(redis_url, episodes, tmp_path):
    _, ids = episodes
    export_dataset(redis_url, tmp_path / "a", ids, progress=False)
    export_dataset(redis_url, tmp_path / "b", ids, progress=False)
    assert _hashes(tmp_path / "a") == _hashes(tmp_path / "b")
    before = _hashes(tmp_path / "a")
    again = export_dataset(redis_url, tmp_path / "a", ids, progress=False)
    assert again.added == [] and again.already == ids and _hashes(tmp_path / "a") == before
    export_dataset(redis_url, tmp_path / "c", ids[:1], progress=False)
    export_dataset(redis_url, tmp_path / "c", ids[1:], progress=False)
    assert _hashes(tmp_path / "c") == before


def test_an_interrupted_export_resumes(redis_url, episodes, tmp_path, monkeypatch):
    _, ids = episodes
    export_dataset(redis_url, tmp_path / "clean", ids, progress=False)
    real, calls = parts_mod.write_part, []

    def dies_on_second(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(export_mod, "write_part", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(redis_url, tmp_path / "ds", ids, progress=False)
    assert not (tmp_path / "ds/meta/info.json").exists() and (tmp_path / "ds/.export/plan.json").exists()
    calls.clear()
    resumed = export_dataset(redis_url, tmp_path / "ds", ids[:1], progress=False)  # the plan brings the rest
    assert calls == [ids[1]] and resumed.added == ids
    assert _hashes(tmp_path / "ds") == _hashes(tmp_path / "clean")


def test_an_interrupted_commit_completes(redis_url, episodes, tmp_path, monkeypatch):
    _, ids = episodes
    export_dataset(redis_url, tmp_path / "clean", ids, progress=False)
    real, moves = export_mod.os.replace, []

    def dies_on_third_move(src, dst):
        moves.append(dst)
        if len(moves) == 3 and "staging" in str(src):
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(export_mod.os, "replace", dies_on_third_move)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(redis_url, tmp_path / "ds", ids, progress=False)
    monkeypatch.setattr(export_mod.os, "replace", real)
    assert export_dataset(redis_url, tmp_path / "ds", ids, progress=False).added == []
    assert _hashes(tmp_path / "ds") == _hashes(tmp_path / "clean")


def test_selection_by_task_and_unexported_and_marking(redis_url, episodes, tmp_path):
    task, ids = episodes
    with EpisodeReader(redis_url) as reader:
        assert all(reader.metadata(e).exported_at is None for e in ids)
    first = export_dataset(redis_url, tmp_path / "a", task=task, progress=False)
    assert first.added == ids
    with EpisodeReader(redis_url) as reader:
        metas = [reader.metadata(e) for e in ids]
    assert all(m.exported_at is not None for m in metas)
    assert {m.extra["export_location"] for m in metas} == {str((tmp_path / "a").resolve())}
    late = f"ds-{uuid.uuid4().hex[:10]}"
    _record(redis_url, late, task, 60, image_every=1)
    try:
        second = export_dataset(redis_url, tmp_path / "b", task=task, unexported=True, progress=False)
        assert second.added == [late]
        with pytest.raises(ExportError, match="no episodes match"):
            export_dataset(redis_url, tmp_path / "c", task=task, unexported=True, progress=False)
        with EpisodeReader(redis_url) as reader:
            assert reader.frame_count(late) == 60  # marked, never deleted
    finally:
        _delete(redis_url, [late])


def test_bad_input_is_one_line(redis_url, episodes, tmp_path):
    _, ids = episodes
    with pytest.raises(ExportError, match="not found"):
        export_dataset(redis_url, tmp_path / "a", ["no-such-episode"], progress=False)
    with pytest.raises(ExportError, match="no episodes match"):
        export_dataset(redis_url, tmp_path / "a", task="no-such-task", progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other/notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a dataset"):
        export_dataset(redis_url, tmp_path / "other", ids, progress=False)
    assert not (tmp_path / "a").exists() and (tmp_path / "other/notes.txt").read_text() == "mine"


def _reasons(bad: dict[str, str]) -> dict[str, str]:
    hint = "(collect with `dexmode collect`, which logs the three VLA cameras)"
    return {
        bad["unknown"]: "not found in the episode log",
        bad["recording"]: "still recording",
        bad["head_only"]: f"logged without wrist_left, wrist_right {hint}",
        bad["no_images"]: f"logged without head_left, wrist_left, wrist_right {hint}",
    }


def _exported_at(url: str, ids: list[str]) -> list[float | None]:
    with EpisodeReader(url) as reader:
        return [reader.metadata(e).exported_at for e in ids]


def test_bad_episodes_are_skipped_with_a_reason_and_the_rest_exported(redis_url, episodes, bad, tmp_path):
    task, ids = episodes
    result = export_dataset(redis_url, tmp_path / "a", [ids[0], *bad.values()], progress=False)
    assert result.added == [ids[0]] and result.total_episodes == 1
    assert result.skipped == _reasons(bad)
    assert _exported_at(redis_url, [ids[0]]) != [None]
    assert _exported_at(redis_url, [bad["recording"], bad["head_only"], bad["no_images"]]) == [None] * 3
    # Without ids: the recording episode is passed over silently, the camera-less ones are reported.
    by_task = export_dataset(redis_url, tmp_path / "a", task=task, progress=False)
    assert by_task.added == [ids[1]] and by_task.already == [ids[0]]
    assert by_task.skipped == {e: _reasons(bad)[e] for e in (bad["head_only"], bad["no_images"])}


def test_an_earlier_plan_drops_what_cannot_be_exported_now(redis_url, episodes, bad, tmp_path):
    _, ids = episodes
    (tmp_path / "ds/.export").mkdir(parents=True)
    (tmp_path / "ds/.export/plan.json").write_text(json.dumps({bad["head_only"]: "x", bad["unknown"]: "y"}))
    result = export_dataset(redis_url, tmp_path / "ds", ids[:1], progress=False)
    assert result.added == ids[:1]
    assert set(result.skipped) == {bad["head_only"], bad["unknown"]}
    assert not (tmp_path / "ds/.export").exists()


def test_nothing_exportable_is_one_line_naming_the_skipped(redis_url, bad, tmp_path, monkeypatch):
    with pytest.raises(ExportError) as err:
        export_dataset(redis_url, tmp_path / "a", list(bad.values()), progress=False)
    reasons = ", ".join(f"{e} ({why})" for e, why in _reasons(bad).items())
    assert str(err.value) == f"no episodes to export; skipped: {reasons}"
    monkeypatch.setattr(export_mod, "SHOWN_SKIPPED", 1)
    with pytest.raises(ExportError, match=r"skipped: \S+ \(not found in the episode log\), and 3 more$"):
        export_dataset(redis_url, tmp_path / "a", list(bad.values()), progress=False)
    assert not (tmp_path / "a").exists()
    assert _exported_at(redis_url, [bad["head_only"], bad["no_images"]]) == [None, None]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("dexmode")
    return subprocess.run([str(exe), "dataset", "export", *args], capture_output=True, text=True, timeout=120)


def test_cli_exports_as_json_and_fails_in_one_line(redis_url, episodes, tmp_path):
    _, ids = episodes
    out = tmp_path / "ds"
    done = _cli("--out", str(out), "--episodes", ids[0], "--episodes", ids[1], "--redis-url", redis_url, "--json")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["added"] == ids and record["total_frames"] == sum(TICKS)
    for args in (["--episodes", "no-such-episode"], ["--task", "no-such-task"]):
        bad = _cli("--out", str(tmp_path / "x"), *args, "--redis-url", redis_url)
        assert bad.returncode == 1 and "Traceback" not in bad.stderr
        assert bad.stderr.strip().startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    (tmp_path / "file").write_text("x")
    bad = _cli("--out", str(tmp_path / "file"), "--episodes", ids[0], "--redis-url", redis_url)
    assert bad.returncode == 1 and len(bad.stderr.strip().splitlines()) == 1
    assert _cli("--redis-url", redis_url).returncode == 2  # --out is required


def test_cli_reports_skipped_episodes_and_exits_1_when_none_is_left(redis_url, episodes, bad, tmp_path):
    _, ids = episodes
    url = ["--redis-url", redis_url]
    mixed = [bad["unknown"], ids[0], bad["recording"], bad["head_only"]]
    done = _cli("--out", str(tmp_path / "ds"), "--episodes", ",".join(mixed), *url, "--json")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["added"] == [ids[0]]
    expected = {e: _reasons(bad)[e] for e in (bad["unknown"], bad["recording"], bad["head_only"])}
    assert record["skipped"] == expected
    assert done.stderr.strip().splitlines() == [f"skipped {e}: {why}" for e, why in expected.items()]
    assert _exported_at(redis_url, [bad["recording"], bad["head_only"]]) == [None, None]
    failed = _cli("--out", str(tmp_path / "x"), "--episodes", bad["unknown"], "--episodes", bad["head_only"], *url)
    assert failed.returncode == 1 and failed.stdout == ""
    lines = failed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: no episodes to export; skipped: ")
    assert bad["unknown"] in lines[0] and bad["head_only"] in lines[0]
