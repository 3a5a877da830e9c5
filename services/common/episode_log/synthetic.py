"""A synthetic but realistic-shaped episode, written through the real episode log (``make demo``).

Shapes and magnitudes follow the embodiment: sinusoidal joint trajectories, gravity-like arm
torques, a grasp in the middle of the episode with sparse fingertip contact wrenches on the right
hand, the IMCopilot trigger raised while the copilot holds the object, VLA chunks every
``ACTION_HORIZON`` ticks (NaN VLA action before the first one), and a few JPEG frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb
from services.common.episode_log.config import WriterConfig
from services.common.episode_log.records import Event, Frame, ImageRecord
from services.common.episode_log.writer import EpisodeWriter
from services.common.errors import ValidationError
from services.common.skills import DEFAULT_SKILL

_GRAVITY_NM = np.array([8.0, 6.0, 2.0, 4.0, 1.0, 0.8, 0.3] * 2, dtype=np.float32)
"""Peak gravity torque per arm joint (shoulder ... wrist), both arms."""


@dataclass(frozen=True)
class SyntheticEpisode:
    """What :func:`record_synthetic_episode` wrote."""

    episode_id: str
    frames: int
    events: int
    images: int


def random_frame(step: int, rng: np.random.Generator, *, with_chunk: bool = True, t0: float = 0.0) -> Frame:
    """A full-size frame of random float32 values (tests, benchmarks); deterministic given ``rng`` and ``t0``.

    Without a chunk the VLA action is NaN.
    """
    f32 = np.float32
    return Frame(
        step=step,
        state=rng.standard_normal(emb.STATE_DIM, dtype=f32),
        action=rng.standard_normal(emb.ACTION_DIM, dtype=f32),
        force=rng.standard_normal(emb.FORCE_DIM, dtype=f32),
        tactile=rng.standard_normal(emb.TACTILE_DIM, dtype=f32),
        vla_action=rng.standard_normal(emb.ACTION_DIM, dtype=f32) if with_chunk else None,  # type: ignore[arg-type]
        hand_source=("vla", "copilot"),
        trigger=float(rng.uniform()),
        sim_time=step / emb.CONTROL_HZ,
        wall_time=t0 + step / emb.CONTROL_HZ,
    )


def _image(step: int, camera_index: int) -> np.ndarray:
    """A 224x224 RGB frame: a colour gradient per camera and a disc that moves with the step."""
    h, w = emb.IMAGE_HEIGHT, emb.IMAGE_WIDTH
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rgb = np.stack([xx / w, yy / h, np.full_like(xx, 0.25 * (1 + camera_index))], axis=-1) * 200.0
    cx, cy = w / 2 + 60 * np.cos(step / 40.0), h / 2 + 40 * np.sin(step / 40.0)
    rgb[(xx - cx) ** 2 + (yy - cy) ** 2 < 20**2] = (230.0, 40.0, 40.0)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _frame(step: int, rng: np.random.Generator, phase: np.ndarray, t0: float, ticks: int) -> Frame:
    t = step / emb.CONTROL_HZ
    grasp = ticks * 0.3 <= step < ticks * 0.8  # the right hand holds an object
    copilot = ticks * 0.4 <= step < ticks * 0.6
    q = 0.4 * np.sin(2 * np.pi * 0.2 * t + phase)
    curl = 0.9 * np.clip((step - ticks * 0.3) / (ticks * 0.05), 0.0, 1.0) if grasp else 0.0
    q[emb.RIGHT_HAND] = 0.2 + curl + 0.02 * np.sin(t + phase[emb.RIGHT_HAND])
    q[emb.BODY] *= 0.25
    state = q.astype(np.float32)
    action = np.zeros(emb.ACTION_DIM, np.float32)
    action[: emb.STATE_DIM] = state + 0.01 * np.cos(2 * np.pi * 0.2 * t + phase)  # a little ahead of q
    action[emb.TRIGGER] = 1.0 if copilot else 0.0
    has_chunk = step >= 5  # the first chunk lands 5 ticks (100 ms) in
    vla = action.copy() if has_chunk else None
    force = (_GRAVITY_NM * np.cos(state[emb.ARM]) + rng.normal(0, 0.05, emb.FORCE_DIM)).astype(np.float32)
    tactile = np.zeros(emb.TACTILE_DIM, np.float32)
    if grasp:
        for finger in emb.FINGERS:
            tip = tactile[emb.tactile_slice("right", finger)]
            tip[:] = rng.normal(0, 0.05, 6)
            tip[2] = 3.0 + 0.5 * np.sin(3 * t) + rng.normal(0, 0.1)  # normal force fz, newtons
    src = "copilot" if copilot else ("vla" if has_chunk else "hold")
    return Frame(
        step=step,
        state=state,
        action=action,
        force=force,
        tactile=tactile,
        vla_action=vla,  # type: ignore[arg-type]  # None = no chunk yet
        hand_source=("vla" if has_chunk else "hold", src),  # type: ignore[arg-type]
        trigger=float(action[emb.TRIGGER]),
        sim_time=t,
        wall_time=t0 + t,
    )


def record_synthetic_episode(
    writer_or_url: EpisodeWriter | str,
    episode_id: str,
    ticks: int = 500,
    *,
    seed: int = 0,
    image_every: int = 100,
    cameras: tuple[str, ...] = emb.VLA_CAMERAS,
    config: WriterConfig | None = None,
) -> SyntheticEpisode:
    """Write a ``ticks``-long synthetic episode (500 ticks = 10 s at 50 Hz).

    Args:
        writer_or_url: an open writer for ``episode_id`` (flushed, left open), or a Redis URL (a
            writer is opened and closed here).
        episode_id: the episode to write.
        ticks: control ticks.
        seed: noise seed.
        image_every: ticks between camera frames (each time one JPEG per camera).
        cameras: cameras to log, in ``CAMERAS`` order.
        config: writer settings when a URL is given.

    Returns:
        Counts of what was written.
    """
    if ticks < 2:
        raise ValidationError("ticks", f"expected >= 2, got {ticks}")
    own = isinstance(writer_or_url, str)
    instruction = "pick up the red cube and hold it"
    if isinstance(writer_or_url, str):
        w = EpisodeWriter(
            writer_or_url, episode_id, task="synthetic_pick", instruction=instruction, seed=seed, config=config
        )
    else:
        w = writer_or_url
        if w.episode_id != episode_id:
            raise ValidationError("episode_id", f"writer is for {w.episode_id!r}, not {episode_id!r}")
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, emb.STATE_DIM)
    t0 = time.time()
    n_events = n_images = 0
    cam_order = sorted(cameras, key=emb.CAMERAS.index)

    def event(kind: str, step: int, **payload: object) -> None:
        nonlocal n_events
        w.append_event(Event(kind, step, payload, wall_time=t0 + step / emb.CONTROL_HZ, sim_time=step / emb.CONTROL_HZ))
        n_events += 1

    event("start", 0, task="synthetic_pick", instruction=instruction)
    for step in range(ticks):
        if step % emb.ACTION_HORIZON == 5:
            event("chunk_received", step, observation_step=step - 5, horizon=emb.ACTION_HORIZON, latency_ms=98.0)
        if step == int(ticks * 0.4):
            event("copilot_engage", step, side="right", skill=DEFAULT_SKILL)
        if step == int(ticks * 0.6):
            event("copilot_release", step, side="right")
        w.append_frame(_frame(step, rng, phase, t0, ticks))
        if step % image_every == 0:
            for cam in cam_order:
                w.append_image(ImageRecord.from_rgb(cam, step, _image(step, emb.CAMERAS.index(cam)), wall_time=t0))
                n_images += 1
    event("stop", ticks - 1, reason="max_steps")
    if own:
        w.close()
    else:
        w.flush()
    return SyntheticEpisode(episode_id, ticks, n_events, n_images)
