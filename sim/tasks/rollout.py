"""Run a task's scripted expert: one episode per seed at the control rate, optionally filmed.

    task = make_task("tabletop_pick")
    res = run_expert(task, seed=0)                       # EpisodeResult(success, progress, steps, metrics, wall_s)
    res = run_expert(task, seed=0, video="out/pick.gif")

Each control tick: the expert reads the state and commands joints (and pedals); the command, merged into the
previous targets, is held for ``substeps`` physics steps; the task tracks its metrics. The episode ends
``settle_s`` after the first success, or at the step limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.common import embodiment as emb
from sim.tasks.base import SimTask, joint_targets

VIDEO_CAMERA = "overview"
VIDEO_FPS = 10.0


@dataclass(frozen=True)
class EpisodeResult:
    """One expert episode.

    Attributes:
        success: the task's rule at the end. progress: in ``[0, 1]`` at the end. steps: control ticks run.
        metrics: the task's named metrics. wall_s: wall-clock seconds of the rollout (reset included).
    """

    success: bool
    progress: float
    steps: int
    metrics: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0


def substeps(task: SimTask) -> int:
    """Physics steps per control tick: the control period over the sim timestep."""
    return max(1, round(1.0 / (emb.CONTROL_HZ * task.sim.timestep)))


def run_expert(
    task: SimTask, seed: int, max_steps: int | None = None, video: str | Path | None = None, camera: str = VIDEO_CAMERA
) -> EpisodeResult:
    """Reset ``task`` from ``seed`` and let its expert act until success plus ``settle_s``, or ``max_steps``.

    Args:
        max_steps: the step limit (default ``task.info.max_steps``).
        video: write a GIF of ``camera`` at ``VIDEO_FPS`` here.
    """
    t0 = time.perf_counter()
    limit = task.info.max_steps if max_steps is None else max_steps
    k, settle = substeps(task), round(task.settle_s * emb.CONTROL_HZ)
    every = max(1, round(emb.CONTROL_HZ / VIDEO_FPS))
    state = task.reset(seed)
    expert = task.expert(seed)
    targets = np.array(task.sim.data.ctrl[: emb.STATE_DIM], dtype=np.float32)
    frames: list[np.ndarray] = []
    done_at: int | None = None
    step = 0
    while step < limit and (done_at is None or step < done_at + settle):
        if video is not None and step % every == 0:
            frames.append(task.sim.render([camera], 240, 320)[camera])
        targets = joint_targets(targets, expert.act(state, step))
        task.sim.step(targets, k)
        task.update()
        state = task.sim.state()
        step += 1
        if done_at is None and task.success():
            done_at = step
    if video is not None:
        write_gif(frames, Path(video))
    return EpisodeResult(task.success(), task.progress(), step, task.metrics(), time.perf_counter() - t0)


def write_gif(frames: list[np.ndarray], path: Path, fps: float = VIDEO_FPS) -> None:
    """``[H, W, 3]`` uint8 frames as a looping GIF."""
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), duration=int(1000 / fps), loop=0)
