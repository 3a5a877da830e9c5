"""``dexmode train vla`` on a small exported dataset: the CLI, the recipe's math, resume, ablations, DDP, serving."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("av")
from jaxtyping import install_import_hook  # noqa: E402

from services.common import embodiment as emb  # noqa: E402

with install_import_hook("services.vla_server.training", "beartype.beartype"):
    from services.vla_server.training import lerobot_data as data  # noqa: E402
    from services.vla_server.training import recipe  # noqa: E402
    from services.vla_server.training.setup import TrainArgs, datasets, model_config  # noqa: E402
    from services.vla_server.training.trainer import Trainer  # noqa: E402

torch.set_num_threads(1)
BIN = Path(sys.executable).parent
TICKS = (60, 50, 40)
FAST = ("--preset", "tiny", "--batch-size", "2", "--lr", "1e-3", "--warmup-steps", "2", "--log-every", "1")


@pytest.fixture(scope="module")
def dataset(redis_url: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short synthetic episodes (images at every tick) exported as a LeRobotDataset."""
    from services.common.datasets import export_dataset
    from services.common.episode_log import EpisodeWriter
    from services.common.episode_log.synthetic import record_synthetic_episode

    ids = [f"tr-{uuid.uuid4().hex[:10]}" for _ in TICKS]
    for seed, (eid, ticks) in enumerate(zip(ids, TICKS, strict=True)):
        with EpisodeWriter(redis_url, eid, task="synthetic_pick", instruction="pick up the red cube", seed=seed) as w:
            record_synthetic_episode(w, eid, ticks, seed=seed, image_every=1)
    out = tmp_path_factory.mktemp("train") / "ds"
    export_dataset(redis_url, out, ids, progress=False)
    return out


def batch_indices(trainer: Trainer, step: int) -> list[int]:
    """The sample indices of ``trainer``'s batch at ``step`` (its epoch's sampler order)."""
    epoch, k = divmod(step, trainer.steps_per_epoch)
    trainer.sampler.set_epoch(epoch)
    b = trainer.args.batch_size
    return list(trainer.sampler)[k * b : (k + 1) * b]


def args(dataset: Path, out: Path, **kw: object) -> TrainArgs:
    base = TrainArgs(dataset=dataset, preset="tiny", out=out, steps=4, batch_size=2, lr=1e-3, warmup_steps=2)
    return replace(base, save_every=2, log_every=1, progress=False, **kw)  # type: ignore[arg-type]


def cli(*argv: str, nproc: int = 0) -> subprocess.CompletedProcess[str]:
    cmd = [str(BIN / "dexmode"), "train", "vla", *argv]
    if nproc:
        cmd = [str(BIN / "torchrun"), "--nproc-per-node", str(nproc), "--no-python", *cmd]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)


def weights(ckpt: str | Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(Path(ckpt) / "model.safetensors"))


# --- the CLI -----------------------------------------------------------------------------------


def test_cli_trains_prints_json_and_the_loss_falls(dataset, tmp_path):
    out = tmp_path / "run"
    aug = ("--random-shift", "4", "--state-noise", "0.02")
    r = cli("--dataset", str(dataset), *FAST, *aug, "--out", str(out), "--steps", "20", "--save-every", "10", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(summary) == {"steps", "final_loss", "val_loss", "checkpoint", "samples_per_s"}
    assert summary["steps"] == 20 and summary["samples_per_s"] > 0 and math.isfinite(summary["val_loss"])
    with open(out / "train.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["step", "loss", "val_loss", "lr", "samples_per_s"] and len(rows) == 20
    losses = [float(r["loss"]) for r in rows]
    assert np.mean(losses[-5:]) < np.mean(losses[:3]) - 0.3, losses
    assert [r["step"] for r in rows if r["val_loss"]] == ["10", "20"]
    extra = json.loads((Path(summary["checkpoint"]) / "config.json").read_text())["extra"]
    assert set(extra) >= {"norm_stats", "dataset", "lineage", "training"}
    assert extra["lineage"]["command"].startswith("dexmode train vla --dataset") and extra["lineage"]["parent"] is None
    assert len(extra["dataset"]["fingerprint"]) == 16
    record = json.loads((out / "record.json").read_text())
    assert record["command"] == extra["lineage"]["command"] and record["result"]["steps"] == 20


def test_a_dataset_that_does_not_fit_the_preset_fails_in_one_line(dataset, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    info = json.loads((bad / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [32]
    (bad / "meta/info.json").write_text(json.dumps(info))
    r = cli("--dataset", str(bad), *FAST, "--out", str(tmp_path / "run"), "--steps", "1")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        "error: feature observation.state: dataset has shape [32], preset tiny expects [63]"
    ]
    assert not (tmp_path / "run").exists()


# --- the recipe ---------------------------------------------------------------------------------


def test_the_copilot_hand_is_masked_while_the_trigger_is_up():
    chunk = np.zeros((4, emb.ACTION_DIM), np.float32)
    chunk[:, emb.TRIGGER] = [0.0, 0.6, 1.0, 0.4]
    vla, cop = 0, data.COPILOT
    source = np.array([[vla, cop], [cop, vla], [vla, cop], [cop, cop]])
    mask = data.loss_mask(chunk, source)
    left, right = mask[:, emb.LEFT_HAND], mask[:, emb.RIGHT_HAND]
    assert left.min(1).tolist() == [1, 0, 1, 1] and np.all(left == left[:, :1])  # up only at steps 1, 2
    assert right.min(1).tolist() == [1, 1, 0, 1] and np.all(right == right[:, :1])
    others = np.delete(mask, np.r_[emb.HAND.start : emb.HAND.stop], axis=1)
    assert np.all(others == 1)  # arms, body and the trigger itself are always targets
    assert data.loss_mask(chunk, None)[:, emb.RIGHT_HAND].min(1).tolist() == [1, 0, 0, 1]  # no hand_source: right


def test_warmup_then_cosine_by_hand():
    s = recipe.Schedule(peak_lr=1e-3, warmup_steps=4, total_steps=14, min_ratio=0.1)
    assert [s.factor(i) for i in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert s.factor(9) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way through the cosine
    assert s.factor(14) == pytest.approx(0.1) and s.factor(20) == pytest.approx(0.1)
    assert s.lr(6) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.2))))


@pytest.mark.parametrize("name", sorted(recipe.ABLATIONS))
def test_ablations_build_the_right_model_flags(name, tmp_path):
    from services.vla_server.model.pi0 import ModeVLA

    cfg = model_config(args(Path("unused"), tmp_path, ablation=name))
    want = {
        "none": (0, 0, 0),
        "no_force": (1, 0, 0),
        "no_tactile": (0, 1, 0),
        "no_copilot": (0, 0, 1),
        "pi0": (1, 1, 0),
    }
    assert (cfg.no_force, cfg.no_tactile, cfg.no_copilot) == tuple(map(bool, want[name]))
    model = ModeVLA(cfg)
    assert (model.mode is None) == (name == "pi0")
    actions, mask = (
        torch.zeros(1, cfg.action_horizon, emb.ACTION_DIM),
        torch.zeros(1, cfg.action_horizon, emb.ACTION_DIM),
    )
    w = model.loss_weights(actions, mask)
    if name == "no_copilot":  # the trigger is not learned and the hand mask is ignored
        assert torch.all(w[..., emb.TRIGGER] == 0) and torch.all(w[..., : emb.TRIGGER] == 1)
    else:
        assert torch.all(w == 0)


def test_an_unknown_ablation_suggests_the_closest():
    with pytest.raises(KeyError, match="no_force"):
        recipe.get_ablation("no_forse")


def test_flow_loss_equals_the_models_compute_loss(dataset, tmp_path):
    from services.vla_server.model.pi0 import ModeVLA
    from services.vla_server.model.tokenizer import make_tokenizer

    a = args(dataset, tmp_path)
    cfg = model_config(a)
    _, train, _ = datasets(a, cfg, make_tokenizer(cfg))
    batch = recipe.collate([train[i] for i in (0, 7, 30)], cfg, seed=0, step=0, augment=True)
    torch.manual_seed(0)
    model = ModeVLA(replace(cfg, mode=replace(cfg.mode, router_jitter=0.0))).train()
    ours, _ = recipe.FlowLoss(model)(batch, recipe.FlowLoss(model).weight_sum(batch))
    theirs, _ = model.compute_loss(batch.inputs, batch.actions, batch.mask, noise=batch.noise, time=batch.time)
    assert float(ours.detach()) == pytest.approx(float(theirs.detach()), rel=1e-6)


def test_random_shift_translates_each_view_by_its_own_offset_and_replicates_the_edge():
    img = torch.arange(2 * 1 * 6 * 6, dtype=torch.float32).reshape(2, 1, 6, 6)
    assert torch.equal(recipe.random_shift(img, np.random.default_rng(0), 0), img)
    rng = np.random.default_rng(3)
    dy, dx = np.random.default_rng(3).integers(0, 5, size=(2, 2)) - 2  # the draw random_shift makes, pad 2
    out = recipe.random_shift(img, rng, 2)
    assert out.shape == img.shape
    for v in range(2):
        src_y = np.clip(np.arange(6) + dy[v], 0, 5)  # output pixel (y, x) reads input (y + dy, x + dx), clamped
        src_x = np.clip(np.arange(6) + dx[v], 0, 5)
        assert torch.equal(out[v, 0], img[v, 0][src_y][:, src_x])


def test_training_augmentation_shifts_views_and_noises_the_state_and_validation_has_none(dataset, tmp_path):
    from services.vla_server.model.tokenizer import make_tokenizer

    a = args(dataset, tmp_path)
    cfg = model_config(a)
    _, train, _ = datasets(a, cfg, make_tokenizer(cfg))
    samples = [train[i] for i in range(0, 64, 4)]
    clean = recipe.collate(samples, cfg, seed=0, step=5, augment=recipe.Augment.none())
    aug = recipe.Augment(jitter=False, shift_px=4, state_noise=0.1)
    noisy = recipe.collate(samples, cfg, seed=0, step=5, augment=aug)
    assert torch.equal(clean.inputs.images, torch.stack([s.images for s in samples]).float() / 127.5 - 1.0)
    assert torch.equal(clean.inputs.state, torch.stack([s.state for s in samples]))
    delta = (noisy.inputs.state - clean.inputs.state).flatten()
    assert 0.08 < float(delta.std()) < 0.12 and abs(float(delta.mean())) < 0.02
    views = zip(noisy.inputs.images.flatten(0, 1), clean.inputs.images.flatten(0, 1), strict=True)
    moved = [not torch.equal(n, c) for n, c in views]
    assert sum(moved) > 0.8 * len(moved)  # a view drawn (0, 0) stays put: 1 in 81
    assert torch.equal(noisy.actions, clean.actions) and torch.equal(noisy.noise, clean.noise)  # targets untouched
    again = recipe.collate(samples, cfg, seed=0, step=5, augment=aug)
    assert torch.equal(again.inputs.images, noisy.inputs.images) and torch.equal(again.inputs.state, noisy.inputs.state)


def test_state_noise_is_given_in_radians_and_scaled_by_each_dims_std(dataset, tmp_path):
    trainer = Trainer(args(dataset, tmp_path, state_noise=0.02, random_shift=4))
    std = trainer.train_ds.norm.std["state"]
    np.testing.assert_allclose(trainer.augment.state_noise, 0.02 / std)
    assert trainer.augment.shift_px == 4 and trainer.augment.jitter
    batch = trainer.batch(0)
    clean = recipe.collate([trainer.train_ds[i] for i in batch_indices(trainer, 0)], trainer.cfg, 0, 0, False)
    raw = (batch.inputs.state - clean.inputs.state) * torch.from_numpy(std)  # back in radians
    assert 0.017 < float(raw.std()) < 0.023


# --- the data -----------------------------------------------------------------------------------


def test_samples_hold_the_chunk_the_views_and_the_mask(dataset, tmp_path):
    from services.vla_server.model.tokenizer import make_tokenizer

    a = args(dataset, tmp_path, val_frac=0.34)
    cfg = model_config(a)
    _, train, val = datasets(a, cfg, make_tokenizer(cfg))
    assert len(train) == TICKS[0] + TICKS[1] and val is not None and len(val) == TICKS[2]  # held out by episode
    last = train[TICKS[0] - 1]  # an episode's last tick: its last action repeats over the whole chunk
    assert last.images.shape == (3, 3, 96, 96) and last.images.dtype == torch.uint8
    assert last.actions.shape == (cfg.action_horizon, emb.ACTION_DIM) and torch.all(last.actions == last.actions[0])
    raw = train.norm.unnormalize("actions", train[0].actions.numpy())
    np.testing.assert_allclose(raw, train.episodes[0].vectors["action"][: cfg.action_horizon], atol=1e-5)
    masked = [train[i].loss_mask[0, emb.RIGHT_HAND].max() == 0 for i in range(TICKS[0])]
    trigger = train.episodes[0].vectors["action"][:, emb.TRIGGER] > 0.5
    assert masked == trigger.tolist() and any(masked)  # synthetic: the copilot holds the right hand while c = 1


def _rename(src: Path, dst: Path, renames: dict[str, str]) -> None:
    """A copy of the dataset with features renamed everywhere (info, stats, parquet, video paths)."""
    import pyarrow.parquet as pq

    shutil.copytree(src, dst)
    for rel in ("meta/info.json", "meta/stats.json"):
        text = (dst / rel).read_text()
        for old, new in renames.items():
            text = text.replace(f'"{old}"', f'"{new}"')
        (dst / rel).write_text(text)
    for path in [*(dst / "data").rglob("*.parquet"), *(dst / "meta/episodes").rglob("*.parquet")]:
        table = pq.read_table(path)
        names = [next((c.replace(o, n) for o, n in renames.items() if o in c), c) for c in table.column_names]
        pq.write_table(table.rename_columns(names), path)
    for old, new in renames.items():
        if (dst / "videos" / old).is_dir():
            (dst / "videos" / old).rename(dst / "videos" / new)


def test_a_dataset_from_elsewhere_trains_through_a_key_map(dataset, tmp_path):
    from services.vla_server.model.tokenizer import make_tokenizer

    renames = {"observation.force": "observation.effort", "observation.images.head_left": "observation.images.top"}
    other = tmp_path / "other"
    _rename(dataset, other, renames)
    cfg = model_config(args(dataset, tmp_path))
    with pytest.raises(data.DatasetError, match="no feature observation.force"):
        datasets(args(other, tmp_path), cfg, make_tokenizer(cfg))
    key_map = data.load_key_map(json.dumps({v: k for k, v in renames.items()}))
    _, mapped, _ = datasets(args(other, tmp_path, key_map=key_map), cfg, make_tokenizer(cfg))
    _, ours, _ = datasets(args(dataset, tmp_path), cfg, make_tokenizer(cfg))
    a, b = mapped[5], ours[5]
    assert torch.equal(a.images, b.images) and torch.equal(a.force, b.force) and torch.equal(a.actions, b.actions)


# --- resume, DDP, serving -------------------------------------------------------------------------


def test_resume_continues_from_the_saved_step_and_equals_an_uninterrupted_run(dataset, tmp_path):
    full = Trainer(args(dataset, tmp_path / "full"))
    full.run()
    first = Trainer(args(dataset, tmp_path / "cut", stop_at=2))
    assert first.run()["steps"] == 2
    second = Trainer(args(dataset, tmp_path / "cut", resume=True))
    assert second.step == 2 and second.resumed_from is not None and second.resumed_from.endswith("step-0000002")
    second.run()
    a, b = full.model.state_dict(), second.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [(tmp_path / d / "train.csv").read_text().splitlines() for d in ("full", "cut")]
    assert [r.split(",")[:4] for r in rows[0]] == [r.split(",")[:4] for r in rows[1]]


def test_two_processes_of_b_make_the_first_update_of_one_process_of_2b(dataset, tmp_path):
    common = ("--dataset", str(dataset), "--preset", "tiny", "--steps", "1", "--lr", "1e-3", "--warmup-steps", "1")
    common += ("--no-color-jitter", "--router-jitter", "0", "--val-frac", "0", "--json")
    two = cli(*common, "--batch-size", "2", "--out", str(tmp_path / "two"), nproc=2)
    one = cli(*common, "--batch-size", "4", "--out", str(tmp_path / "one"))
    assert two.returncode == 0 and one.returncode == 0, two.stderr[-2000:] + one.stderr[-2000:]
    assert len(two.stdout.strip().splitlines()) == 1  # only rank 0 prints
    s2, s1 = json.loads(two.stdout), json.loads(one.stdout)
    assert s2["final_loss"] == pytest.approx(s1["final_loss"], rel=1e-5)
    w2, w1 = weights(s2["checkpoint"]), weights(s1["checkpoint"])
    worst = max((w2[k] - w1[k]).abs().max().item() for k in w1)
    assert worst < 5e-5  # lr 1e-3: the first AdamW step moves every weight by ~1e-3
    assert json.loads((Path(s2["checkpoint"]) / "config.json").read_text())["extra"]["training"]["world_size"] == 2


def test_the_trained_checkpoint_is_served(dataset, tmp_path):
    from services.common.vla_values import synthetic_observation
    from services.vla_server.engine import EngineConfig, VlaEngine

    summary = Trainer(args(dataset, tmp_path / "run", steps=2)).run()
    engine = VlaEngine.load(checkpoint=summary["checkpoint"], config=EngineConfig(warmup=False))
    assert engine.checkpoint_id.startswith("step-0000002-") and engine.norm is not None
    chunk = engine.infer_blocking(synthetic_observation(0), seed=1)
    assert chunk.actions.shape == (50, emb.ACTION_DIM) and np.isfinite(chunk.actions).all()


@pytest.mark.gpu
def test_bf16_autocast_trains_on_cuda(dataset, tmp_path):
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    trainer = Trainer(args(dataset, tmp_path / "gpu", steps=3, device="cuda"))
    with torch.autocast("cuda", dtype=torch.bfloat16):
        assert trainer._autocast() is not None
    summary = trainer.run()
    assert trainer.model.action_in_proj.weight.dtype == torch.float32  # fp32 master weights
    assert math.isfinite(summary["final_loss"]) and math.isfinite(summary["val_loss"])


def test_init_from_a_checkpoint_copies_what_matches_and_records_the_parent(dataset, tmp_path):
    parent = Trainer(args(dataset, tmp_path / "parent", steps=2)).run()["checkpoint"]
    child = Trainer(args(dataset, tmp_path / "child", steps=1, ablation="pi0", init_from=Path(parent)))
    assert child.model.mode is None and child.parent["path"] == parent and child.parent["fresh_tensors"] == 0
    theirs = weights(parent)
    assert all(torch.equal(v, theirs[k]) for k, v in child.model.state_dict().items())
    summary = child.run()
    extra = json.loads((Path(summary["checkpoint"]) / "config.json").read_text())["extra"]
    assert extra["lineage"]["parent"]["path"] == parent and extra["training"]["ablation"] == "pi0"
