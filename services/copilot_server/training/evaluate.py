"""``dexmode eval copilot``: the Table-I analog per object for the student, the teacher and the gait baseline.

A trial is one randomized episode (domain randomization on, seeds disjoint from training) run for 20 s; its
success rule is the skill's (``services.common.skills.SkillSpec.succeeded``):

- ``rotate``: success = the object turned ≥ 2π about the target axis within 20 s and was never dropped;
- ``hold``: success = the object was never dropped in 20 s of random wrenches.

Per object: success rate, drop rate, mean rotation speed about the axis (rad/s, over the time held).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.common.skills import DEFAULT_AXIS, TRAINED_SKILL, skill_spec
from services.copilot_server.checkpoint import CHECKPOINT_ROOT, skill_dir
from services.copilot_server.experts import ExpertMixture, TeacherSet, load_student_policy, load_teacher_policy
from services.copilot_server.policy import StudentPolicy, TeacherPolicy
from services.copilot_server.training.envs import sim_config
from services.copilot_server.training.gait_baseline import FingerGait

Controller = Callable[[dict[str, np.ndarray], Any], np.ndarray]
"""``(obs, env) -> Δθ [N, 22]``: obs is the sim's dict (``policy``, ``critic``)."""


@dataclass(frozen=True)
class EvalOptions:
    skill: str = TRAINED_SKILL
    trials: int = 30
    axis: str = DEFAULT_AXIS
    objects: tuple[str, ...] = ("pingpong", "tennis", "apple")
    seed: int = 1000
    baseline: bool = True
    teacher: bool = True
    threads: int = 2
    seconds: float = 20.0
    root: Path | None = None


def student_controller(policy: StudentPolicy | ExpertMixture, routes: list[np.ndarray] | None = None) -> Controller:
    """The student's mean action; a mixture's route per env and step is appended to ``routes`` when given."""

    evidence: list[torch.Tensor] = []  # a mixture routes each env by its evidence since the episode began

    def act(obs: dict[str, np.ndarray], env: Any) -> np.ndarray:
        o = torch.from_numpy(obs["policy"])
        with torch.inference_mode():
            if not isinstance(policy, ExpertMixture):
                return policy(o).numpy()
            acts, ev = policy.step(o, evidence[0] if evidence else None, torch.from_numpy(env.episode_length_buf == 0))
            evidence[:] = [ev]
            if routes is not None:
                routes.append(ev.argmax(dim=-1).numpy())
            return acts.numpy()

    return act


def teacher_controller(policy: TeacherPolicy) -> Controller:
    def act(obs: dict[str, np.ndarray], env: Any) -> np.ndarray:
        d = obs["policy"].shape[1]
        with torch.inference_mode():
            return policy(torch.from_numpy(obs["policy"]), torch.from_numpy(obs["critic"][:, d:])).numpy()

    return act


def gait_controller(skill: str, axis: str, seed: int) -> Controller:
    """Open loop: the gait's joint targets turned into Δθ from the env's own last targets."""
    state: dict[str, FingerGait] = {}
    hold = skill_spec(skill).axis_agnostic  # an axis-agnostic skill gets the hold gait

    def act(obs: dict[str, np.ndarray], env: Any) -> np.ndarray:
        if "gait" not in state:
            state["gait"] = FingerGait(env.targets.copy(), axis=axis, hold=hold, seed=seed, dt=env.dt)
        q_ref = state["gait"].next()
        return np.clip((q_ref - env.targets) / env.cfg.action_scale, -1.0, 1.0)

    return act


def run_trials(
    skill: str, obj: str, axis: str, controller: Controller, trials: int, seed: int, threads: int, seconds: float
) -> dict[str, float]:
    """``trials`` parallel episodes of ``seconds``; returns success/drop rates and mean rad/s."""
    from sim.envs.inhand import InHandVecEnv

    spec = skill_spec(skill)
    preset = spec.sim_preset(axis)
    if preset not in spec.sim_presets:
        raise ValueError(f"skill {skill!r} has no axis {axis!r}")
    # One step past the horizon so no trial is cut by a time-out inside it.
    cfg = sim_config(skill, obj, preset, trials, threads, seed, episode_s=seconds + 1.0)
    env = InHandVecEnv(cfg)
    obs = env.reset(seed=seed)
    steps = round(seconds * cfg.control_hz)
    alive = np.ones(trials, dtype=bool)
    angle = np.zeros(trials)
    best = np.full(trials, -np.inf)
    held_s = np.full(trials, seconds)
    for k in range(steps):
        before = env.rotation.copy()
        obs, _, dropped, _, _ = env.step(controller(obs, env))
        newly = alive & dropped
        angle = np.where(newly, before, np.where(alive, env.rotation, angle))
        held_s = np.where(newly, k * env.dt, held_s)
        alive &= ~dropped
        best = np.where(alive, np.maximum(best, env.rotation), best)
    env.close()
    success = np.array([spec.succeeded(float(b), not a) for b, a in zip(best, alive, strict=True)], dtype=bool)
    rad_s = angle / np.maximum(held_s, env.dt)
    return {
        "success_rate": round(float(success.mean()), 4),
        "drop_rate": round(float((~alive).mean()), 4),
        "rad_per_s": round(float(rad_s.mean()), 4),
        "successes": int(success.sum()),
        "trials": trials,
    }


def _record_name(opts: EvalOptions) -> str:
    axis_free = opts.axis == DEFAULT_AXIS or skill_spec(opts.skill).axis_agnostic
    return "eval.json" if axis_free else f"eval_{opts.axis}.json"


def default_out(opts: EvalOptions) -> Path:
    """Where an evaluation writes by default: ``out/eval/copilot/<skill>/eval[_<axis>].json`` (cwd-relative)."""
    return Path("out") / "eval" / "copilot" / opts.skill / _record_name(opts)


def record_path(opts: EvalOptions) -> Path:
    """The record kept beside the evaluated checkpoint (``<root>/<skill>/eval[_<axis>].json``)."""
    return skill_dir(opts.skill, opts.root or CHECKPOINT_ROOT) / _record_name(opts)


def run_eval(opts: EvalOptions, out: Path | None = None, update_record: bool = False) -> dict[str, Any]:
    """The whole table; writes the JSON to ``out`` (default :func:`default_out`), and to the checkpoint's own
    record (:func:`record_path`) only when ``update_record``."""
    torch.set_num_threads(1)
    t0 = time.time()
    student, cfg = load_student_policy(opts.skill, opts.root)
    # name -> object -> controller (a teacher set is told the object: it is the privileged oracle)
    routes: dict[str, list[np.ndarray]] = {}
    controllers: dict[str, Callable[[str], Controller]] = {
        "policy": lambda obj: student_controller(student, routes.setdefault(obj, []))
    }
    if opts.teacher and (skill_dir(opts.skill, opts.root) / "teacher.safetensors").is_file():
        teacher = load_teacher_policy(opts.skill, opts.root)
        controllers["teacher"] = lambda obj: teacher_controller(
            teacher.for_object(obj) if isinstance(teacher, TeacherSet) else teacher
        )
    if opts.baseline:
        controllers["baseline"] = lambda obj: gait_controller(opts.skill, opts.axis, opts.seed)
    result: dict[str, Any] = {}
    for name, make in controllers.items():
        result[name] = {
            obj: run_trials(opts.skill, obj, opts.axis, make(obj), opts.trials, opts.seed, opts.threads, opts.seconds)
            for obj in opts.objects
        }
        result[name]["overall"] = _overall(result[name])
    if isinstance(student, ExpertMixture):  # how often the router picked the object's own expert
        result["routing"] = {
            obj: {"own_expert_rate": round(float(np.mean(np.concatenate(routes[obj]) == student.names.index(obj))), 4)}
            for obj in opts.objects
            if obj in student.names and routes.get(obj)
        }
    result["meta"] = {
        "skill": opts.skill,
        "axis": opts.axis,
        "trials_per_object": opts.trials,
        "seed": opts.seed,
        "seconds": opts.seconds,
        "success": skill_spec(opts.skill).success_text,
        "checkpoint_id": cfg.checkpoint_id,
        "domain_randomization": True,
        "eval_wall_s": round(time.time() - t0, 1),
        "command": f"dexmode eval copilot --skill {opts.skill} --axis {opts.axis} --trials {opts.trials} --json",
    }
    for path in [out or default_out(opts)] + ([record_path(opts)] if update_record else []):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _overall(per_obj: dict[str, dict[str, float]]) -> dict[str, float]:
    vals = list(per_obj.values())
    n = sum(v["trials"] for v in vals)
    s = sum(v["successes"] for v in vals)
    return {
        "success_rate": round(s / max(n, 1), 4),
        "drop_rate": round(sum(v["drop_rate"] * v["trials"] for v in vals) / max(n, 1), 4),
        "rad_per_s": round(sum(v["rad_per_s"] * v["trials"] for v in vals) / max(n, 1), 4),
        "successes": s,
        "trials": n,
    }


def format_table(result: dict[str, Any]) -> str:
    """The paper's Table I layout: one row per object, ``k/n (p%)`` per method, with drop rate and rad/s."""
    methods = [m for m in ("baseline", "teacher", "policy") if m in result]
    label = {"baseline": "Gait baseline", "teacher": "Teacher (priv.)", "policy": "IMCopilot (student)"}
    if result.get("on_robot"):
        label["baseline"] = "Grasp alone"
    objs = [o for o in result[methods[0]] if o != "overall"] + ["overall"]
    head = f"{'Object':<10}" + "".join(f" | {label[m]:^30}" for m in methods)
    sub = f"{'':<10}" + "".join(f" | {'success':>12} {'drop':>6} {'rad/s':>9}" for _ in methods)
    lines = [head, sub, "-" * len(head)]
    for o in objs:
        row = f"{o:<10}"
        for m in methods:
            r = result[m][o]
            frac = f"{r['successes']:>3}/{r['trials']:<3}({100 * r['success_rate']:3.0f}%)"
            row += f" | {frac} {100 * r['drop_rate']:5.0f}% {r['rad_per_s']:9.3f}"
        lines.append(row)
    if result.get("routing"):
        own = ", ".join(f"{o} {100 * r['own_expert_rate']:.1f}%" for o, r in result["routing"].items())
        lines.append(f"router picked the object's own expert: {own}")
    meta = result.get("meta", {})
    lines.append(f"skill={meta.get('skill')} axis={meta.get('axis')} checkpoint={meta.get('checkpoint_id')}")
    return "\n".join(lines)
