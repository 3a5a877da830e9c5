"""``dexmode train copilot-experts``: join per-object runs into one skill behind a router (``experts.py``).

Each expert is a skill directory exported by ``dexmode train copilot --object <name>``. The router is trained on
observations each object's own expert visits (and some visited while another expert acts, the states a wrong
route leads to), then on those the mixture itself visits (router in the loop); :func:`compose` writes one skill
checkpoint in the layout :mod:`services.copilot_server.experts` loads::

    dexmode train copilot-experts --skill rotate --expert pingpong=DIR --expert tennis=DIR --expert apple=DIR
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from services.common.skills import skill_spec
from services.copilot_server.checkpoint import SkillConfig, file_digest, skill_dir
from services.copilot_server.experts import ExpertMixture, TeacherSet, single_student, single_teacher


@dataclass(frozen=True)
class RouterOptions:
    """How the router's data is gathered and fitted.

    Attributes:
        envs_per_object: parallel envs per (object, axis) while gathering.
        steps: control steps per (object, axis): a whole episode, since the grasp changes as the object turns
            (a router fitted on the first seconds alone misroutes later in a trial). Many envs as well: it must
            generalize across domain-randomization draws.
        stride: record every ``stride``-th step (neighbouring steps are nearly the same state).
        rounds: round 0 is driven by the experts; each later round by the mixture itself (router in the loop,
            DAgger-style), so the router also learns the states its own choices lead to.
        foreign: fraction of envs in which a random *other* expert acts (states a wrong route leads to).
        epochs, lr, batch: the cross-entropy fit.
        holdout: fraction of envs whose states are held out to measure accuracy.
    """

    envs_per_object: int = 128
    steps: int = 400
    stride: int = 4
    rounds: int = 2
    foreign: float = 0.25
    epochs: int = 30
    lr: float = 1e-3
    batch: int = 1024
    holdout: float = 0.2
    hidden: tuple[int, ...] = (128, 64)
    threads: int = 2
    seed: int = 0


def _check_compatible(configs: dict[str, SkillConfig]) -> SkillConfig:
    first_name, first = next(iter(configs.items()))
    for name, cfg in configs.items():
        for key in ("skill", "axes", "control_hz", "action_scale", "joint_lower", "joint_upper", "obs"):
            if getattr(cfg, key) != getattr(first, key):
                raise ValueError(f"expert {name!r} differs from {first_name!r} in {key}: the router needs one contract")
        for key in ("latent_dim", "priv_dim", "head_hidden", "adapt_hidden", "encoder_hidden"):
            if getattr(cfg, key) != getattr(first, key):
                raise ValueError(f"expert {name!r} differs from {first_name!r} in {key}")
        if cfg.experts:
            raise ValueError(f"expert {name!r} is itself a set of experts; compose from single-policy runs")
    return first


def gather_router_data(
    mixture: ExpertMixture, skill: str, axes: Sequence[str], opts: RouterOptions, round_: int = 0
) -> tuple[Tensor, Tensor, Tensor]:
    """``(obs, label, is_holdout)`` from rollouts on every expert's object and axis.

    Round 0: each env is driven by the object's own expert, or (a ``foreign`` fraction) by another one.
    Later rounds: the mixture drives every env, routed by its current router.
    """
    from tqdm import tqdm

    from services.copilot_server.training.envs import sim_config
    from sim.envs.inhand import InHandVecEnv

    rng = np.random.default_rng(opts.seed)
    n, k = opts.envs_per_object, len(mixture.names)
    obs_l, lab_l, hold_l = [], [], []
    jobs = [(i, name, axis) for i, name in enumerate(mixture.names) for axis in axes]
    bar = tqdm(total=len(jobs) * opts.steps, unit="step", desc=f"router data, round {round_}", mininterval=2.0)
    for j, (label, name, axis) in enumerate(jobs):
        preset = skill_spec(skill).sim_preset(axis)
        seed = 50_000 + opts.seed * 1000 + round_ * 100 + j
        env = InHandVecEnv(sim_config(skill, name, preset, n, opts.threads, seed))
        obs = env.reset()
        actor = np.full(n, label)
        foreign = rng.uniform(size=n) < opts.foreign
        actor[foreign] = (label + rng.integers(1, k, size=int(foreign.sum()))) % k
        holdout = rng.uniform(size=n) < opts.holdout
        ev = None
        for t in range(opts.steps):
            o = torch.from_numpy(obs["policy"])
            if t % opts.stride == 0:
                obs_l.append(o)
                lab_l.append(torch.full((n,), label))
                hold_l.append(torch.from_numpy(holdout))
            with torch.inference_mode():
                if round_ > 0:  # routed the way a served stream is: by the evidence since its episode began
                    acts, ev = mixture.step(o, ev, torch.from_numpy(env.episode_length_buf == 0))
                else:
                    acts = mixture.act(o, torch.from_numpy(actor))
            obs, *_ = env.step(acts.clamp(-1, 1).numpy())
            bar.update(1)
        env.close()
    bar.close()
    return torch.cat(obs_l), torch.cat(lab_l), torch.cat(hold_l)


def _accuracy(names: Sequence[str], pred: Tensor, truth: Tensor) -> dict[str, float | None]:
    """Per object: the fraction of its states routed to its own expert."""
    return {
        name: round(float((pred[truth == i] == i).float().mean()), 4) if bool((truth == i).any()) else None
        for i, name in enumerate(names)
    }


def fit_router(mixture: ExpertMixture, obs: Tensor, labels: Tensor, holdout: Tensor, opts: RouterOptions) -> dict:
    """Cross-entropy on the training split; returns per-object held-out accuracy."""
    train_o, train_y = obs[~holdout], labels[~holdout]
    mixture.router_normalizer.train()
    mixture.router_normalizer.update(train_o)  # type: ignore[operator]
    mixture.router_normalizer.eval()
    optim = torch.optim.Adam(mixture.router.parameters(), lr=opts.lr)
    gen = torch.Generator().manual_seed(opts.seed)
    for _ in range(opts.epochs):
        perm = torch.randperm(len(train_o), generator=gen)
        for i in range(0, len(perm), opts.batch):
            idx = perm[i : i + opts.batch]
            loss = nn.functional.cross_entropy(mixture.logits(train_o[idx]), train_y[idx])
            optim.zero_grad()
            loss.backward()
            optim.step()
    with torch.no_grad():
        pred = mixture.route(obs[holdout])
    acc = _accuracy(mixture.names, pred, labels[holdout])
    return {"holdout_accuracy": acc, "train_states": int(len(train_o)), "holdout_states": int(holdout.sum())}


def compose(skill: str, sources: dict[str, Path], out_root: Path, opts: RouterOptions = RouterOptions()) -> SkillConfig:
    """Load each object's exported skill directory, train the router, write one skill under ``out_root``."""
    t0 = time.time()
    torch.manual_seed(opts.seed)
    configs, students, teachers = {}, [], []
    for name, src in sources.items():
        if not (src / "config.json").is_file():
            raise FileNotFoundError(f"expert {name!r}: {src} holds no config.json (pass the skill directory)")
        cfg = SkillConfig.from_json(json.loads((src / "config.json").read_text()))
        if cfg.skill != skill:
            raise ValueError(f"expert {name!r} at {src} is a {cfg.skill!r} checkpoint, not {skill!r}")
        configs[name] = cfg
        st = single_student(cfg)
        st.load_state_dict(load_file(str(src / "student.safetensors")))
        students.append(st.eval().requires_grad_(False))
        te = single_teacher(cfg)
        te.load_state_dict(load_file(str(src / "teacher.safetensors")))
        teachers.append(te.eval().requires_grad_(False))
    base = _check_compatible(configs)
    names = list(sources)
    mixture = ExpertMixture(students, names, opts.hidden)
    data = gather_router_data(mixture, skill, base.axes, opts)
    router = fit_router(mixture, *data, opts)
    for r in range(1, opts.rounds):  # the router in the loop: its own state distribution, then refit on all
        mixture.eval()
        new = gather_router_data(mixture, skill, base.axes, opts, round_=r)
        with torch.no_grad():
            pred = mixture.route(new[0])
        router[f"round{r}_accuracy_before_refit"] = _accuracy(mixture.names, pred, new[1])
        data = tuple(torch.cat([a, b]) for a, b in zip(data, new, strict=True))  # type: ignore[assignment]
        router = fit_router(mixture, *data, opts) | {k: v for k, v in router.items() if k.startswith("round")}
    router["options"] = opts.__dict__ | {"hidden": list(opts.hidden)}
    mixture.eval().requires_grad_(False)
    out = skill_dir(skill, out_root)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in mixture.state_dict().items()}, str(out / "student.safetensors"))
    teacher_set = TeacherSet(teachers, names)
    save_file({k: v.contiguous() for k, v in teacher_set.state_dict().items()}, str(out / "teacher.safetensors"))
    srcs = " ".join(f"--expert {n}={p}" for n, p in sources.items())
    record: dict[str, Any] = {
        "command": f"dexmode train copilot-experts --skill {skill} {srcs} --seed {opts.seed}",
        "seed": opts.seed,
        "objects": names,
        "router": router | {"wall_s": round(time.time() - t0, 1)},
        "experts": {
            n: {"source": str(p), "checkpoint_id": configs[n].checkpoint_id, **configs[n].training}
            for n, p in sources.items()
        },
        "wall_s": round(sum(float(c.training.get("wall_s", 0.0)) for c in configs.values()) + time.time() - t0, 1),
    }
    cfg = replace(
        base,
        experts=tuple(names),
        router_hidden=tuple(opts.hidden),
        router_decay=mixture.decay,
        checkpoint_id=f"{skill}-{file_digest(out / 'student.safetensors')}",
        training=record,
    )
    (out / "config.json").write_text(json.dumps(cfg.to_json(), indent=2) + "\n")
    return cfg
