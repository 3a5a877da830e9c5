"""Composing real tiny per-object runs behind a router, then serving and evaluating the composed skill."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from services.common.types import HandObservation
from services.copilot_server.checkpoint import SkillConfig, load_config
from services.copilot_server.engine import CopilotEngine
from services.copilot_server.experts import ExpertMixture, TeacherSet, load_student_policy, load_teacher_policy
from services.copilot_server.training.evaluate import EvalOptions, run_eval
from services.copilot_server.training.router import RouterOptions, compose
from services.copilot_server.training.train import TrainOptions, run


@pytest.fixture(scope="module")
def expert_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two real (tiny) per-object runs, exported the way ``dexmode train copilot --object X --out`` does."""
    root = tmp_path_factory.mktemp("experts")
    out = {}
    for k, obj in enumerate(("pingpong", "apple")):
        opts = TrainOptions(
            skill="rotate",
            objects=obj,
            teacher_steps=24 * 4,
            student_steps=16 * 4,
            num_envs=4,
            threads=1,
            seed=k,
            run_dir=root / f"run_{obj}",
            checkpoint_root=root / f"ckpt_{obj}",
        )
        run(opts)
        out[obj] = root / f"ckpt_{obj}" / "rotate"
    return out


@pytest.fixture(scope="module")
def composed(expert_runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SkillConfig]:
    root = tmp_path_factory.mktemp("composed")
    cfg = compose(
        "rotate", expert_runs, root, RouterOptions(envs_per_object=4, steps=40, stride=2, epochs=40, threads=1)
    )
    return root, cfg


def test_composed_skill_records_its_experts_and_recognises_the_object(composed: tuple[Path, SkillConfig]) -> None:
    root, cfg = composed
    assert cfg.experts == ("pingpong", "apple") and cfg.axes == ("z+", "z-")
    on_disk = load_config("rotate", root)
    assert on_disk.experts == cfg.experts and on_disk.checkpoint_id == cfg.checkpoint_id
    assert set(on_disk.training["experts"]) == {"pingpong", "apple"}
    assert on_disk.training["command"].startswith("dexmode train copilot-experts --skill rotate")
    # a 40 mm ball and an 80 mm apple sit in visibly different grasps: held-out states are told apart
    acc = on_disk.training["router"]["holdout_accuracy"]
    assert acc["pingpong"] >= 0.95 and acc["apple"] >= 0.95, acc
    # round 1 is driven by the mixture itself; its accuracy is measured before the router refits on it
    assert set(on_disk.training["router"]["round1_accuracy_before_refit"]) == {"pingpong", "apple"}
    policy, _ = load_student_policy("rotate", root)
    teacher = load_teacher_policy("rotate", root)
    assert isinstance(policy, ExpertMixture) and isinstance(teacher, TeacherSet)
    with pytest.raises(ValueError, match="no expert for object 'tennis'"):
        teacher.for_object("tennis")


def test_engine_serves_a_composed_skill_like_any_other(composed: tuple[Path, SkillConfig]) -> None:
    root, cfg = composed
    engine = CopilotEngine.from_checkpoints(root)
    sk = engine.skills["rotate"]
    assert isinstance(sk.policy, ExpertMixture)
    q = np.full(22, 0.3, dtype=np.float32)
    obs = HandObservation("right", q, q, np.zeros(30, dtype=np.float32), skill="rotate", axis="z+")
    stream = engine.open_stream()
    for _ in range(4):
        cmd = engine.step(stream, obs)
        assert cmd.target.shape == (22,) and np.isfinite(cmd.target).all()
        assert cmd.checkpoint_id == cfg.checkpoint_id
    engine.close_stream(stream)


def test_a_stream_routes_by_the_evidence_it_accumulated_and_a_new_axis_starts_afresh(
    composed: tuple[Path, SkillConfig],
) -> None:
    from services.copilot_server.engine import HandStream

    root, _ = composed
    engine = CopilotEngine.from_checkpoints(root)
    mix = engine.skills["rotate"].policy
    assert isinstance(mix, ExpertMixture) and mix.decay == 0.95
    rng = np.random.default_rng(0)
    stream, shadow = engine.open_stream(), HandStream()  # the shadow sees the same history: same observations
    expected = None
    for axis in ("z+", "z+", "z+", "z+", "z-", "z-"):
        q = rng.uniform(0.0, 1.0, 22).astype(np.float32)
        obs = HandObservation("right", q, q, rng.normal(size=30).astype(np.float32), skill="rotate", axis=axis)
        fresh = shadow.key is not None and shadow.key[1] != axis
        _, vec = engine.observe(shadow, obs)
        o = torch.from_numpy(vec)[None]
        with torch.no_grad():  # e_t = 0.95·e_{t−1} + log p(k | o_t); a new axis starts from nothing
            logp = torch.log_softmax(mix.logits(o), dim=-1)
            expected = logp if expected is None or fresh else 0.95 * expected + logp
            want = np.clip(mix.experts[int(expected.argmax())](o)[0].numpy(), -1.0, 1.0)
        cmd = engine.step(stream, obs)
        np.testing.assert_allclose(np.asarray(stream.evidence).reshape(-1), expected.numpy().reshape(-1), atol=1e-5)
        np.testing.assert_allclose(cmd.delta, want, rtol=1e-5, atol=1e-6)
    engine.close_stream(stream)


def test_eval_reports_routing_and_tells_the_teacher_the_object(composed: tuple[Path, SkillConfig]) -> None:
    root, _ = composed
    res = run_eval(
        EvalOptions(skill="rotate", trials=2, objects=("pingpong", "apple"), seconds=1.0, threads=1, root=root),
        out=root / "eval.json",
    )
    assert {"policy", "teacher", "baseline", "routing"} <= set(res)
    assert set(res["routing"]) == {"pingpong", "apple"}
    assert all(0.0 <= r["own_expert_rate"] <= 1.0 for r in res["routing"].values())
    assert json.loads((root / "eval.json").read_text())["routing"] == res["routing"]


def test_compose_refuses_experts_with_different_contracts(expert_runs: dict[str, Path], tmp_path: Path) -> None:
    odd = tmp_path / "odd"
    odd.mkdir()
    for f in ("student.safetensors", "teacher.safetensors"):
        (odd / f).write_bytes((expert_runs["apple"] / f).read_bytes())
    cfg = load_config("rotate", expert_runs["apple"].parent)
    (odd / "config.json").write_text(json.dumps(replace(cfg, action_scale=0.5).to_json()))
    with pytest.raises(ValueError, match="action_scale"):
        compose("rotate", {"pingpong": expert_runs["pingpong"], "apple": odd}, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        compose("rotate", {"pingpong": expert_runs["pingpong"], "apple": tmp_path}, tmp_path / "out")


def test_cli_rejects_a_malformed_expert_argument(tmp_path: Path) -> None:
    from dexmode.cli import app

    result = CliRunner().invoke(app, ["train", "copilot-experts", "--expert", "pingpong", "--out", str(tmp_path)])
    assert result.exit_code != 0 and "NAME=SKILL_DIR" in result.output
    # the per-object runs it joins are still trained by the plain command
    result = CliRunner().invoke(app, ["train", "copilot", "--help"])
    assert result.exit_code == 0 and "--init-from" in result.output
