"""Offscreen rendering (EGL by default), one reused ``mujoco.Renderer`` per image size."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from services.common import embodiment as emb


class CameraRenderer:
    """Renders named cameras of one model; shadows, reflections and anti-aliasing off by default.

    Anti-aliasing is ``model.vis.quality.offsamples`` (the scenes set 0); shadows and reflections
    are scene flags, switched per renderer.
    """

    def __init__(self, model: mujoco.MjModel, *, shadows: bool = False) -> None:
        self.model = model
        self.shadows = shadows
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def render(
        self, data: mujoco.MjData, cameras: list[str] | tuple[str, ...], height: int, width: int
    ) -> dict[str, np.ndarray]:
        """``{camera: [height, width, 3] uint8}``; ``base`` is accepted as an alias of ``head_left``."""
        r = self._renderer(height, width)
        out = {}
        for cam in cameras:
            r.update_scene(data, camera=emb.CAMERA_ALIASES.get(cam, cam))
            out[cam] = r.render().copy()
        return out

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def _renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (height, width)
        if key not in self._renderers:
            r = mujoco.Renderer(self.model, height, width)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._renderers[key] = r
        return self._renderers[key]


def key_frame_strip(gif: str | Path, out: str | Path, frames: int, fps: float, title: str = "") -> Path:
    """``frames`` evenly spaced frames of an episode GIF side by side, each labelled with its time; a PNG."""
    import imageio.v3 as iio
    from PIL import Image, ImageDraw

    video = iio.imread(str(gif), index=None)[..., :3]
    picks = np.linspace(0, len(video) - 1, frames).round().astype(int)
    h, w = video.shape[1:3]
    head = 18 if title else 0
    sheet = Image.new("RGB", (w * frames, h + head + 16), "white")
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((4, 2), title, fill="black")
    for k, i in enumerate(picks):
        sheet.paste(Image.fromarray(video[i]), (k * w, head))
        draw.text((k * w + 4, head + h + 2), f"t = {i / fps:.1f} s", fill="black")
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
