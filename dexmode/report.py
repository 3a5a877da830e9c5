"""Turn a logged episode into what a person looks at: a head-camera GIF and a PNG plot over time.

Everything here is read back from the episode log, so the outputs prove what was stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common import embodiment as emb

_SOURCE_CODE = {s: i for i, s in enumerate(emb.HAND_SOURCES)}


@dataclass(frozen=True)
class EpisodeSeries:
    """Per-tick arrays of one episode, ``T`` ticks."""

    step: np.ndarray  # [T]
    t: np.ndarray  # [T] seconds since the first tick
    force: np.ndarray  # [T, 14]
    tactile: np.ndarray  # [T, 60]
    trigger: np.ndarray  # [T]
    sources: np.ndarray  # [T, 2] index into HAND_SOURCES
    action: np.ndarray  # [T, 64]
    state: np.ndarray  # [T, 63]
    chunk_steps: np.ndarray  # [C] steps at which chunks arrived
    expert_counts: np.ndarray  # [C, E] tokens per expert per chunk (E = 0 when not logged)


def load_series(reader, episode_id: str) -> EpisodeSeries:  # type: ignore[no-untyped-def]
    frames = list(reader.frames(episode_id))
    if not frames:
        raise ValueError(f"episode {episode_id} has no frames")
    sim = np.array([f.sim_time for f in frames])
    times = sim if sim.max() > 0 else np.array([f.wall_time for f in frames])
    chunks = [e for e in reader.events(episode_id) if e.kind == "chunk_received"]
    counts = [np.asarray(e.payload.get("expert_counts", []), dtype=float) for e in chunks]
    width = max((len(c) for c in counts), default=0)
    return EpisodeSeries(
        step=np.array([f.step for f in frames]),
        t=times - times[0],
        force=np.stack([f.force for f in frames]),
        tactile=np.stack([f.tactile for f in frames]),
        trigger=np.array([f.trigger for f in frames]),
        sources=np.array([[_SOURCE_CODE[s] for s in f.hand_source] for f in frames]),
        action=np.stack([f.action for f in frames]),
        state=np.stack([f.state for f in frames]),
        chunk_steps=np.array([e.step for e in chunks]),
        expert_counts=np.array([c if len(c) == width else np.zeros(width) for c in counts]).reshape(len(counts), width),
    )


def plot_episode(series: EpisodeSeries, path: Path, title: str = "") -> Path:
    """Arm torques, fingertip normal forces, trigger + hand sources, and MoE routing over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True, constrained_layout=True)
    ax = axes[0]
    for j in range(emb.FORCE_DIM):
        ax.plot(series.t, series.force[:, j], lw=0.8, label=emb.FORCE_NAMES[j] if j in (3, 10) else None)
    ax.set_ylabel("arm torque [N·m]")
    ax.set_title(title or "episode")
    ax.legend(loc="upper right", fontsize=7)

    ax = axes[1]
    for side in emb.SIDES:
        for finger in emb.FINGERS:
            sl = emb.tactile_slice(side, finger)
            fmag = np.linalg.norm(series.tactile[:, sl][:, :3], axis=1)
            ax.plot(series.t, fmag, lw=0.8, ls="-" if side == "left" else "--", label=f"{side[0]}.{finger}")
    ax.set_ylabel("fingertip |F| [N]")
    ax.legend(loc="upper right", fontsize=6, ncol=5)

    ax = axes[2]
    ax.plot(series.t, series.trigger, color="k", lw=1.2, label="trigger c")
    ax.axhline(0.5, color="gray", lw=0.6, ls=":")
    for k, side in enumerate(emb.SIDES):
        ax.step(series.t, 1.2 + 0.35 * k + 0.08 * series.sources[:, k], where="post", label=f"{side} hand source")
    ax.set_yticks([0, 0.5, 1.0] + [1.2 + 0.35 * k + 0.08 * i for k in range(2) for i in range(len(emb.HAND_SOURCES))])
    ax.set_yticklabels(["0", "0.5", "1"] + [f"{s[0]}:{n}" for s in emb.SIDES for n in emb.HAND_SOURCES], fontsize=6)
    ax.set_ylabel("trigger / source")
    ax.legend(loc="upper left", fontsize=7)

    ax = axes[3]
    if series.expert_counts.size:
        t_chunk = np.interp(series.chunk_steps, series.step, series.t)
        frac = series.expert_counts / np.maximum(series.expert_counts.sum(1, keepdims=True), 1)
        bottom = np.zeros(len(t_chunk))
        width = max(float(np.min(np.diff(t_chunk))) * 0.8, 0.05) if len(t_chunk) > 1 else 0.5
        for e in range(frac.shape[1]):
            ax.bar(t_chunk, frac[:, e], bottom=bottom, width=width, label=f"E{e}")
            bottom += frac[:, e]
        ax.legend(loc="upper right", fontsize=6, ncol=8)
        ax.set_ylabel("MoE routing\n(token share)")
    else:
        ax.text(0.5, 0.5, "no expert routing logged", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_gif(reader, episode_id: str, path: Path, camera: str = "head_left", fps: float = 10.0) -> int:  # type: ignore[no-untyped-def]
    """Write the logged frames of one camera as an animated GIF; returns the frame count."""
    from PIL import Image

    frames = [Image.fromarray(rec.rgb()) for rec in reader.images(episode_id, camera=camera)]
    if not frames:
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)
