"""A tiny real training run: teacher PPO iterations, export, resume, student distillation (real MuJoCo, rsl_rl)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from services.copilot_server.engine import CopilotEngine
from services.copilot_server.training.train import TrainOptions, run


def test_tiny_run_exports_resumes_and_logs_reward_terms(tmp_path: Path) -> None:
    per_iter = 24 * 12  # num_steps_per_env × num_envs (6 instances × 2 envs)
    opts = TrainOptions(
        skill="rotate",
        objects="all",
        teacher_steps=per_iter,
        student_steps=16 * 12,
        num_envs=12,
        threads=1,
        run_dir=tmp_path / "run",
        checkpoint_root=tmp_path / "ckpt",
    )
    run(opts)
    cfg = json.loads((tmp_path / "ckpt" / "rotate" / "config.json").read_text())
    assert cfg["training"]["teacher_env_steps"] == per_iter and cfg["axes"] == ["z+", "z-"]
    assert cfg["obs"]["history"] == 3 and cfg["latent_dim"] == 8 and cfg["priv_dim"] == 19
    first = load_file(str(tmp_path / "ckpt" / "rotate" / "teacher.safetensors"))
    # resume continues from the saved state, to the new total
    run(TrainOptions(**{**opts.__dict__, "teacher_steps": 2 * per_iter, "student_steps": 0, "resume": True}))
    cfg = json.loads((tmp_path / "ckpt" / "rotate" / "config.json").read_text())
    assert cfg["training"]["teacher_env_steps"] == 2 * per_iter
    second = load_file(str(tmp_path / "ckpt" / "rotate" / "teacher.safetensors"))
    assert any(not torch.equal(first[k], second[k]) for k in first)
    with (tmp_path / "run" / "teacher.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [per_iter, 2 * per_iter]
    assert {"value", "surrogate", "lr"} <= set(rows[0])
    # the served engine loads what the trainer exported
    engine = CopilotEngine.from_checkpoints(tmp_path / "ckpt")
    assert engine.skills["rotate"].config.checkpoint_id.startswith("rotate-")


def test_warm_start_loads_the_exported_actor_and_warms_the_critic_first(tmp_path: Path) -> None:
    per_iter = 24 * 12
    base = TrainOptions(
        skill="rotate",
        objects="all",
        teacher_steps=per_iter,
        student_steps=0,
        num_envs=12,
        threads=1,
        run_dir=tmp_path / "a",
        checkpoint_root=tmp_path / "ckpt_a",
    )
    run(base)
    exported = tmp_path / "ckpt_a" / "rotate" / "teacher.safetensors"
    before = load_file(str(exported))
    # one critic-only iteration: the warm-started actor comes out exactly as it went in
    warm = TrainOptions(
        **{
            **base.__dict__,
            "run_dir": tmp_path / "b",
            "checkpoint_root": tmp_path / "ckpt_b",
            "init_teacher": exported,
            "critic_warmup": 1,
        }
    )
    run(warm)
    after = load_file(str(tmp_path / "ckpt_b" / "rotate" / "teacher.safetensors"))
    for k in before:
        if "normalizer" not in k:  # the observation statistics keep updating during the rollout
            assert torch.equal(before[k], after[k]), k
    cfg = json.loads((tmp_path / "ckpt_b" / "rotate" / "config.json").read_text())
    assert "--init-from" in cfg["training"]["command"]
    with (tmp_path / "b" / "teacher.csv").open() as f:
        assert float(next(csv.DictReader(f))["lr"]) == base.teacher.learning_rate


def test_distillation_trains_the_head_only_when_asked(tmp_path: Path) -> None:
    """Default: only ``adapt`` learns (the head is the teacher's). ``train_head``: the head learns as well."""
    from services.copilot_server.training.envs import make_env
    from services.copilot_server.training.metrics import MetricsLog
    from services.copilot_server.training.student import StudentConfig, StudentTrainer
    from services.copilot_server.training.teacher import TeacherConfig, TeacherTrainer

    torch.manual_seed(0)
    env, _ = make_env("rotate", "tennis", 4, 1, 0)
    teacher = TeacherTrainer(env, TeacherConfig(), tmp_path / "t").deterministic()
    ref = {k: v.clone() for k, v in teacher.head.state_dict().items()}
    heads = {}
    for train_head in (False, True):
        cfg = StudentConfig(train_head=train_head, rollout_steps=8, minibatch=16)
        trainer = StudentTrainer(env, teacher, cfg, tmp_path / str(train_head))
        log = MetricsLog(tmp_path / f"s{train_head}.csv", prefix="student/")
        trainer.learn(8 * 4 * 2, log)
        log.close()
        heads[train_head] = trainer.student.head.state_dict()
    assert all(torch.equal(heads[False][k], ref[k]) for k in ref), "the default student changed the teacher's head"
    assert any(not torch.equal(heads[True][k], ref[k]) for k in ref), "train_head left the head untouched"
    assert all(torch.equal(teacher.head.state_dict()[k], ref[k]) for k in ref), "the teacher itself must not train"


def test_student_rl_starts_from_the_distilled_student_and_exports_a_student(tmp_path: Path) -> None:
    """PPO on the student's own observations: critic-only iterations leave it bit for bit, then it learns."""
    from services.copilot_server.training.teacher import TeacherConfig

    per_iter = 24 * 4
    base = TrainOptions(skill="rotate", objects="tennis", teacher_steps=per_iter, student_steps=16 * 4, num_envs=4)
    run(TrainOptions(**{**base.__dict__, "threads": 1, "run_dir": tmp_path / "a", "checkpoint_root": tmp_path / "src"}))
    src = tmp_path / "src" / "rotate"
    source = load_file(str(src / "student.safetensors"))
    rl = {**base.__dict__, "phase": "student-rl", "init_student": src, "teacher": TeacherConfig(student_actor=True)}
    run(TrainOptions(**{**rl, "critic_warmup": 1, "run_dir": tmp_path / "b", "checkpoint_root": tmp_path / "warm"}))
    warm = load_file(str(tmp_path / "warm" / "rotate" / "student.safetensors"))
    assert set(warm) == set(source) and all(torch.equal(warm[k], source[k]) for k in source)
    rl_opts = {**rl, "teacher_steps": 3 * per_iter, "critic_warmup": 1}
    run(TrainOptions(**{**rl_opts, "run_dir": tmp_path / "c", "checkpoint_root": tmp_path / "rl"}))
    tuned = load_file(str(tmp_path / "rl" / "rotate" / "student.safetensors"))
    assert any(not torch.equal(tuned[k], source[k]) for k in source)
    assert all(torch.equal(tuned[k], source[k]) for k in source if k.startswith("obs_normalizer."))
    cfg = json.loads((tmp_path / "rl" / "rotate" / "config.json").read_text())
    assert cfg["training"]["student_rl_env_steps"] == 3 * per_iter and cfg["checkpoint_id"].startswith("rotate-")
    assert f"--phase student-rl --seed 0 --init-from {src}" in cfg["training"]["student_rl_command"]
    assert (tmp_path / "rl" / "rotate" / "teacher.safetensors").is_file()
    engine = CopilotEngine.from_checkpoints(tmp_path / "rl")
    assert engine.skills["rotate"].config.checkpoint_id == cfg["checkpoint_id"]
