"""``dexmode train copilot``: teacher (PPO) then student (latent distillation), exported to ``<out>/<skill>``.

One command and a seed reproduce a checkpoint::

    dexmode train copilot --skill rotate --object all --steps 20000000 --student-steps 2000000 --seed 0

Metrics go to ``out/runs/copilot/<skill>/{teacher,student}.csv`` (+ TensorBoard); resume state is
``out/runs/copilot/<skill>/*_state.pt``; every checkpoint also exports the small shipped files (a few hundred kB)
so intermediate checkpoints can be committed while the run continues.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from services.common.skills import TRAINED_SKILL, skill_spec
from services.copilot_server.checkpoint import OUTPUT_ROOT, ObsSpec, SkillConfig, file_digest, skill_dir
from services.copilot_server.training.envs import EnvSpec, make_env
from services.copilot_server.training.metrics import MetricsLog
from services.copilot_server.training.student import StudentConfig, StudentTrainer
from services.copilot_server.training.teacher import TeacherConfig, TeacherTrainer

REPO = Path(__file__).resolve().parents[3]


@dataclass(frozen=True)
class TrainOptions:
    skill: str = TRAINED_SKILL
    objects: str = "all"
    teacher_steps: int = 20_000_000
    student_steps: int = 2_000_000
    phase: str = "both"
    resume: bool = False
    num_envs: int = 256
    threads: int = 2
    seed: int = 0
    run_dir: Path | None = None
    checkpoint_root: Path | None = None
    init_teacher: Path | None = None
    """Warm-start the teacher's actor from this exported ``teacher.safetensors`` (fresh critic)."""
    critic_warmup: int = 20
    """Critic-only iterations after a warm start."""
    presets: str = ""
    """Comma-separated env presets replacing the skill's (a repeated one gets more envs); see ``make_env``."""
    init_student: Path | None = None
    """``phase="student-rl"``: the skill directory whose distilled student PPO fine-tunes."""
    teacher: TeacherConfig = TeacherConfig()
    student: StudentConfig = StudentConfig()


def _state_dict(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}


def _sim_commit() -> str:
    """The last commit touching ``sim/`` (the env a policy saw), ``+dirty`` when the tree differs from it."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "log", "-1", "--format=%h", "--", "sim"], cwd=REPO, capture_output=True, text=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "sim"], cwd=REPO, capture_output=True, text=True)
    except OSError:
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def train_command(opts: TrainOptions) -> str:
    """The ``dexmode train copilot`` command line that reproduces ``opts`` (recorded in every export)."""
    rl = opts.phase == "student-rl"
    init = opts.init_student if rl else opts.init_teacher
    parts = [
        f"dexmode train copilot --skill {opts.skill} --object {opts.objects} --steps {opts.teacher_steps}",
        "" if rl else f"--student-steps {opts.student_steps}",
        "" if opts.phase == "both" else f"--phase {opts.phase}",
        f"--seed {opts.seed}",
        f"--init-from {init}" if init else "",
        "--student-train-head" if opts.student.train_head else "",
        f"--presets {opts.presets}" if opts.presets else "",
        f"--lr {opts.teacher.learning_rate:g} --init-std {opts.teacher.init_std:g}" if rl else "",
    ]
    return " ".join(p for p in parts if p)


class Exporter:
    """Writes the shipped files of a skill: weights, config.json (with the training record)."""

    def __init__(self, opts: TrainOptions, spec: EnvSpec, started: float, prior_wall_s: float) -> None:
        self.opts, self.spec, self.started, self.prior_wall_s = opts, spec, started, prior_wall_s
        self.dir = skill_dir(opts.skill, opts.checkpoint_root or OUTPUT_ROOT)
        self.record: dict[str, Any] = self._load_record()

    def _load_record(self) -> dict[str, Any]:
        path = self.dir / "config.json"
        if self.opts.resume and path.is_file():
            return dict(json.loads(path.read_text()).get("training", {}))
        return {}

    def wall_s(self) -> float:
        return self.prior_wall_s + time.time() - self.started

    def config(self, obs: ObsSpec, priv_dim: int, checkpoint_id: str) -> SkillConfig:
        t, s = self.opts.teacher, self.opts.student
        return SkillConfig(
            skill=self.opts.skill,
            axes=self.spec.axes,
            control_hz=self.spec.control_hz,
            action_scale=self.spec.action_scale,
            joint_lower=self.spec.joint_lower,
            joint_upper=self.spec.joint_upper,
            obs=obs,
            latent_dim=t.latent_dim,
            priv_dim=priv_dim,
            head_hidden=t.actor_hidden,
            adapt_hidden=s.adapt_hidden,
            encoder_hidden=t.encoder_hidden,
            checkpoint_id=checkpoint_id,
            axis_agnostic=skill_spec(self.opts.skill).axis_agnostic,
            training=self.record,
        )

    def export(self, name: str, module: torch.nn.Module, **record: Any) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / f"{name}.safetensors"
        save_file(_state_dict(module), str(path))
        self.record.update(record)
        self.record.update(
            {
                "command": train_command(self.opts),
                "seed": self.opts.seed,
                "objects": list(self.spec.objects),
                "num_envs": self.opts.num_envs,
                "env_threads": self.opts.threads,
                "wall_s": round(self.wall_s(), 1),
                "env": self.spec.env_config,
                "teacher_cfg": self.opts.teacher.to_json(),
                "student_cfg": self.opts.student.to_json(),
                "torch_threads": torch.get_num_threads(),
                f"{name}_sim_commit": _sim_commit(),
            }
        )
        student = self.dir / "student.safetensors"
        cid = f"{self.opts.skill}-{file_digest(student)}" if student.is_file() else f"{self.opts.skill}-teacher-only"
        cfg = self.config(self.spec.obs, self.spec.priv_dim, cid)
        (self.dir / "config.json").write_text(json.dumps(cfg.to_json(), indent=2) + "\n")


def student_rl(opts: TrainOptions, env: Any, run_dir: Path) -> None:
    """PPO fine-tuning of a distilled student on its own observations (asymmetric critic, fresh).

    Reads the student, teacher and config of ``opts.init_student``; writes the same three files under
    ``opts.checkpoint_root/<skill>`` with the fine-tuned student and the record extended by ``student_rl_*``.
    """
    import shutil

    from services.copilot_server.experts import load_student_policy

    src = opts.init_student
    if src is None or not (src / "student.safetensors").is_file():
        raise ValueError(f"--phase student-rl needs --init-from a skill directory with a student; got {src}")
    student, cfg = load_student_policy(src.name, src.parent)
    if cfg.experts:
        raise ValueError(f"{src} is a set of experts; fine-tune each expert's own directory")
    if cfg.skill != opts.skill:
        raise ValueError(f"{src} holds a {cfg.skill!r} student, not {opts.skill!r}")
    trainer = TeacherTrainer(env, opts.teacher, run_dir)
    resumed = opts.resume and trainer.load()
    if not resumed:
        trainer.actor.load_student(student)  # type: ignore[attr-defined]
    out = skill_dir(opts.skill, opts.checkpoint_root or OUTPUT_ROOT)
    out.mkdir(parents=True, exist_ok=True)
    if (src / "teacher.safetensors").is_file() and src.resolve() != out.resolve():
        shutil.copy(src / "teacher.safetensors", out / "teacher.safetensors")  # the student's teacher, unchanged
    started = time.time()

    def export(t: TeacherTrainer) -> None:
        save_file(_state_dict(t.actor.to_student()), str(out / "student.safetensors"))  # type: ignore[attr-defined]
        record = dict(cfg.training) | {
            "student_rl_env_steps": t.env_steps,
            "student_rl_wall_s": round(time.time() - started, 1),
            "student_rl_source": str(src),
            "student_rl_cfg": opts.teacher.to_json(),
            "student_rl_command": train_command(opts),
        }
        record["wall_s"] = round(float(cfg.training.get("wall_s", 0.0)) + record["student_rl_wall_s"], 1)
        cid = f"{opts.skill}-{file_digest(out / 'student.safetensors')}"
        new = dataclasses.replace(cfg, checkpoint_id=cid, training=record)
        (out / "config.json").write_text(json.dumps(new.to_json(), indent=2) + "\n")

    log = MetricsLog(run_dir / "student_rl.csv", prefix="student_rl/")
    trainer.learn(opts.teacher_steps, log, on_checkpoint=export, critic_warmup=0 if resumed else opts.critic_warmup)
    log.close()


def run(opts: TrainOptions) -> None:
    """Train ``opts.skill`` (teacher, student or both) and export the shipped checkpoint."""
    torch.set_num_threads(1)  # the env's worker threads own the cores; the MLPs are small
    torch.manual_seed(opts.seed)
    run_dir = opts.run_dir or Path("out") / "runs" / "copilot" / opts.skill
    run_dir.mkdir(parents=True, exist_ok=True)
    env, spec = make_env(opts.skill, opts.objects, opts.num_envs, opts.threads, opts.seed, presets=opts.presets)
    if opts.phase == "student-rl":
        student_rl(opts, env, run_dir)
        return
    prior = 0.0
    wall_file = run_dir / "wall_s.json"
    if opts.resume and wall_file.is_file():
        prior = float(json.loads(wall_file.read_text()).get("wall_s", 0.0))
    started = time.time()
    exporter = Exporter(opts, spec, started, prior)

    def save_wall() -> None:
        wall_file.write_text(json.dumps({"wall_s": exporter.wall_s()}))

    teacher = TeacherTrainer(env, opts.teacher, run_dir)
    warmup = 0
    resumed = (opts.resume or opts.phase == "student") and teacher.load()
    if opts.init_teacher is not None and not resumed:
        teacher.init_from(opts.init_teacher)
        warmup = opts.critic_warmup
    if opts.phase in ("teacher", "both"):
        log = MetricsLog(run_dir / "teacher.csv", prefix="teacher/")

        def on_teacher(t: TeacherTrainer) -> None:
            save_wall()
            exporter.export(
                "teacher", t.deterministic(), teacher_env_steps=t.env_steps, teacher_wall_s=exporter.wall_s()
            )

        teacher.learn(opts.teacher_steps, log, on_checkpoint=on_teacher, critic_warmup=warmup)
        log.close()
    if opts.phase in ("student", "both") and opts.student_steps > 0:
        student = StudentTrainer(env, teacher.deterministic(), opts.student, run_dir)
        if opts.resume:
            student.load()
        slog = MetricsLog(run_dir / "student.csv", prefix="student/")

        def on_student(s: StudentTrainer) -> None:
            save_wall()
            exporter.export("student", s.student, student_env_steps=s.env_steps, total_wall_s=exporter.wall_s())

        student.learn(opts.student_steps, slog, on_checkpoint=on_student)
        slog.close()
    save_wall()
