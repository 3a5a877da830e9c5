"""`make demo` / `dexmode demo`: the most complete main job on the embedded default.

That is an autonomous episode through the whole stack (``autonomous``, the default). ``synthetic`` only
records a synthetic episode through the real episode log and reads it back, with no servers. Every line
printed reports something that was done and read back.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

from services.common import embodiment as emb


def run_demo(out: Path, seconds: float = 10.0, mode: str = "autonomous") -> int:
    """Run the demo; returns a process exit code."""
    if mode not in ("autonomous", "synthetic"):
        raise ValueError(f"unknown demo mode {mode!r}; expected 'autonomous' or 'synthetic'")
    if mode == "autonomous":
        from dexmode.demo_autonomous import run_autonomous_demo

        return run_autonomous_demo(out=out, seconds=seconds)
    return run_synthetic_demo(out=out, seconds=seconds)


def run_synthetic_demo(out: Path, seconds: float = 10.0) -> int:
    """Embedded Redis → a synthetic episode through the real writer → read back → print and plot it."""
    from dexmode.report import load_series, plot_episode, write_gif
    from services.common.episode_log import EpisodeReader
    from services.common.episode_log.synthetic import record_synthetic_episode
    from services.common.store import acquire_store, store_dir

    ticks = int(round(seconds * emb.CONTROL_HZ))
    episode_id = f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
    store = acquire_store()
    try:
        where = "REDIS_URL" if store.source == "url" else f"the embedded store in {store_dir()}, {store.source}"
        print(f"[demo] Redis {store.url} ({where})")
        t0 = time.perf_counter()
        wrote = record_synthetic_episode(store.url, episode_id, ticks=ticks, image_every=emb.CONTROL_HZ)
        dt = time.perf_counter() - t0
        print(
            f"[demo] recorded synthetic episode {episode_id}: {wrote.frames} frames, {wrote.events} events, "
            f"{wrote.images} JPEG images in {dt * 1e3:.0f} ms"
        )
        with EpisodeReader(store.url) as reader:
            s = reader.summary(episode_id)
            print(f"[demo] read back: {s.ticks} ticks, steps {s.first_step}..{s.last_step}, {s.duration_s:.2f} s")
            print(f"[demo]   events: {dict(s.events_by_kind)}")
            print(f"[demo]   cameras: {dict(s.cameras)}")
            from services.common.episode_log import episode_keys

            print(f"[demo]   stored under: {', '.join(episode_keys(episode_id))}")
            out.mkdir(parents=True, exist_ok=True)
            plot = plot_episode(load_series(reader, episode_id), out / "episode.png", title=f"synthetic {episode_id}")
            n = write_gif(reader, episode_id, out / "head_left.gif")
            print(f"[demo] wrote {plot} and {out / 'head_left.gif'} ({n} frames) from the log")
    finally:
        store.close()
    print(f"[demo] the episode stays in the store: dexmode episodes show {episode_id}")
    return 0
