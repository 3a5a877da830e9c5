"""Sim benchmarks: physics real-time factor, render cost, in-hand env throughput, each task's expert episode."""

from __future__ import annotations

import time

import mujoco
import numpy as np


def physics_rtf(seconds: float = 2.0) -> float:
    """Sim seconds per wall second of the full robot in ``tabletop`` holding its home pose, one core."""
    from sim.simulator import Simulator

    sim = Simulator("tabletop")
    n = round(seconds / sim.timestep)
    t = time.perf_counter()
    mujoco.mj_step(sim.model, sim.data, n)
    return n * sim.timestep / (time.perf_counter() - t)


def task_rtf(name: str, seed: int = 0, max_steps: int | None = None) -> float:
    """Sim seconds per wall second of one expert episode of task ``name`` (reset, planning and physics; no
    rendering), one core."""
    from services.common import embodiment as emb
    from sim.tasks import make_task
    from sim.tasks.rollout import run_expert

    res = run_expert(make_task(name), seed, max_steps=max_steps)
    return res.steps / emb.CONTROL_HZ / res.wall_s


def render_ms(size: int = 224, frames: int = 20) -> float:
    """Milliseconds per ``size``² frame per camera (average over the four robot cameras)."""
    from services.common import embodiment as emb
    from sim.simulator import Simulator

    sim = Simulator("tabletop")
    sim.render(list(emb.CAMERAS), size, size)  # warm-up: context and renderer creation
    t = time.perf_counter()
    for _ in range(frames):
        sim.render(list(emb.CAMERAS), size, size)
    return 1e3 * (time.perf_counter() - t) / (frames * len(emb.CAMERAS))


def inhand_steps_per_s(threads: int, num_envs: int = 64, steps: int = 40, obj: str = "tennis") -> float:
    """Control steps per second of the in-hand env (all envs together), random actions."""
    from sim.envs.config import InHandConfig
    from sim.envs.inhand import InHandVecEnv

    env = InHandVecEnv(InHandConfig(obj=obj, num_envs=num_envs, num_threads=threads))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps, num_envs, env.num_actions))
    env.step(acts[0])
    t = time.perf_counter()
    for a in acts:
        env.step(a)
    rate = steps * num_envs / (time.perf_counter() - t)
    env.close()
    return rate


def raw_steps_per_s(num_envs: int = 64, steps: int = 40, obj: str = "tennis") -> float:
    """The same models and the same PD targets stepped by a bare ``ctrl = q; mj_step(m, d, substeps)``
    loop on one thread (targets precomputed from the same random actions as the env run)."""
    from sim.envs.config import InHandConfig
    from sim.envs.inhand import InHandVecEnv

    env = InHandVecEnv(InHandConfig(obj=obj, num_envs=num_envs, num_threads=1))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps + 1, num_envs, env.num_actions))
    q, targets = env.targets.copy(), []
    for a in acts:
        q = np.clip(q + env.cfg.action_scale * a, env.q_lo, env.q_hi)
        targets.append(q)
    k, pairs = env.cfg.substeps, list(zip(env.models, env.datas, strict=True))
    for i, (m, d) in enumerate(pairs):
        d.ctrl[:] = targets[0][i]
        mujoco.mj_step(m, d, k)
    t = time.perf_counter()
    for q in targets[1:]:
        for i, (m, d) in enumerate(pairs):
            d.ctrl[:] = q[i]
            mujoco.mj_step(m, d, k)
    rate = steps * num_envs / (time.perf_counter() - t)
    env.close()
    return rate


def _best(fn, repeats: int):  # type: ignore[no-untyped-def]
    """Best of ``repeats`` runs: on a shared box the fastest run is the least disturbed one."""
    return max(fn() for _ in range(repeats))


def run(quick: bool = False, repeats: int = 3) -> dict[str, object]:
    """All figures of ``dexmode sim bench`` (rates: best of ``repeats``)."""
    from sim.tasks import task_names

    steps, k = (10, 1) if quick else (40, repeats)
    one = _best(lambda: inhand_steps_per_s(1, steps=steps), k)
    raw = _best(lambda: raw_steps_per_s(steps=steps), k)
    tasks = {n: _best(lambda n=n: task_rtf(n, max_steps=50 if quick else None), k) for n in task_names()}
    return {
        "physics_rtf": _best(lambda: physics_rtf(0.5 if quick else 2.0), k),
        "render_ms_224": -_best(lambda: -render_ms(frames=3 if quick else 20), k),
        "inhand_env_steps_per_s": {"1": one, "2": _best(lambda: inhand_steps_per_s(2, steps=steps), k)},
        "inhand_raw_steps_per_s": raw,
        "inhand_env_vs_raw": one / raw,
        "inhand_substeps": 10,
        "inhand_num_envs": 64,
        "task_rtf": tasks,
    }
