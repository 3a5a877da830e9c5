"""MP4 video for the dataset: one H.264 stream per camera, encoded per episode, remuxed into shared files.

Encoding is deterministic: libx264 with one thread, fixed options, no B-frames (so pts == dts and no
edit list), and ``bitexact`` muxing (no library version or time in the container). A GOP of 2 keeps
random access cheap, as LeRobot's default does. ``av`` (the ``dataset`` extra) is imported here only.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import numpy as np

from services.common import embodiment as emb

CODEC = "libx264"
PIX_FMT = "yuv420p"
ENCODER_OPTIONS = {"preset": "ultrafast", "crf": "23", "g": "2", "bf": "0", "threads": "1"}
_MUX_OPTIONS = {"fflags": "+bitexact", "movflags": "faststart"}
_MPEG, _JPEG = 1, 2  # AVColorRange: limited, full


def video_info(fps: int) -> dict[str, Any]:
    """The ``info`` block of a video feature in ``meta/info.json`` (what LeRobot's ``get_video_info`` reports)."""
    return {
        "video.height": emb.IMAGE_HEIGHT,
        "video.width": emb.IMAGE_WIDTH,
        "video.codec": "h264",
        "video.pix_fmt": PIX_FMT,
        "video.fps": fps,
        "video.channels": 3,
        "video.g": int(ENCODER_OPTIONS["g"]),
        "video.crf": int(ENCODER_OPTIONS["crf"]),
        "video.preset": ENCODER_OPTIONS["preset"],
        "has_audio": False,
        "is_depth_map": False,
    }


class EpisodeVideo:
    """Writes one camera's frames of one episode to an MP4, frame ``i`` at ``i / fps`` seconds.

    ``image(jpeg)`` decodes a JPEG once (libavcodec, straight to YUV); ``write(image)`` may then repeat
    it (a held image).
    """

    def __init__(self, path: Path, fps: int) -> None:
        import av

        self._av = av
        self.path = path
        self._out: Any = av.open(str(path), "w", format="mp4", options=_MUX_OPTIONS)
        self._stream: Any = cast(Any, self._out.add_stream(CODEC, rate=fps, options=ENCODER_OPTIONS))
        self._stream.width, self._stream.height, self._stream.pix_fmt = emb.IMAGE_WIDTH, emb.IMAGE_HEIGHT, PIX_FMT
        self._fps = fps
        self._jpeg: Any = av.CodecContext.create("mjpeg", "r")
        self._to_yuv = av.video.reformatter.VideoReformatter()  # one each: their scaler contexts are cached
        self._to_rgb = av.video.reformatter.VideoReformatter()
        self.frames = 0

    def image(self, jpeg: bytes) -> Image:
        """A JPEG as a frame ready to ``write``.

        Raises:
            ValueError: not a decodable JPEG, or not ``IMAGE_HEIGHT x IMAGE_WIDTH``.
        """
        try:
            decoded = self._jpeg.decode(self._av.Packet(jpeg))
        except self._av.FFmpegError as exc:
            raise ValueError(f"undecodable JPEG ({exc})") from None
        if len(decoded) != 1:
            raise ValueError("undecodable JPEG")
        src = decoded[0]
        if (src.height, src.width) != (emb.IMAGE_HEIGHT, emb.IMAGE_WIDTH):
            raise ValueError(f"image is {src.height}x{src.width}, expected {emb.IMAGE_HEIGHT}x{emb.IMAGE_WIDTH}")
        # JPEG is full range; the video is limited ("MPEG") range, what players and decoders assume for yuv420p
        yuv = self._to_yuv.reformat(
            src, format=PIX_FMT, src_color_range=src.color_range or _JPEG, dst_color_range=_MPEG
        )
        return Image(src, yuv, self._to_rgb)

    def write(self, image: Image) -> None:
        frame = image.yuv
        frame.pts, frame.time_base = self.frames, Fraction(1, self._fps)
        self._out.mux(self._stream.encode(frame))
        self.frames += 1

    def close(self) -> None:
        self._out.mux(self._stream.encode(None))
        self._out.close()


class Image:
    """A decoded camera image: the frame the encoder takes, and its RGB pixels on demand (computed once)."""

    def __init__(self, src: Any, yuv: Any, to_rgb: Any) -> None:
        self._src, self.yuv, self._to_rgb = src, yuv, to_rgb
        self._rgb: np.ndarray | None = None

    def rgb(self) -> np.ndarray:
        """``[H, W, 3]`` uint8."""
        if self._rgb is None:
            self._rgb = self._to_rgb.reformat(self._src, format="rgb24").to_ndarray()
        return self._rgb


def concat(inputs: Sequence[Path], output: Path) -> list[int]:
    """Remux ``inputs`` (same encoder settings) one after the other into ``output``; returns frames per input.

    No re-encoding: packets are copied with their timestamps shifted by the frames before them.
    """
    import av

    counts: list[int] = []
    with av.open(str(output), "w", format="mp4", options=_MUX_OPTIONS) as out:
        dst: Any = None
        offset = 0
        for path in inputs:
            with av.open(str(path)) as src:
                stream: Any = src.streams.video[0]
                if dst is None:
                    dst = out.add_stream_from_template(stream)
                    dst.time_base = stream.time_base
                tb = stream.time_base
                per_frame = int(1 / (tb * Fraction(stream.average_rate)))  # ticks per frame
                n = 0
                for packet in src.demux(stream):
                    if packet.dts is None:
                        continue
                    packet.pts += offset * per_frame
                    packet.dts += offset * per_frame
                    packet.stream = dst
                    out.mux(packet)
                    n += 1
            counts.append(n)
            offset += n
    return counts


def decode(path: Path) -> list[tuple[float, np.ndarray]]:
    """Every frame of an MP4 as ``(seconds, [H, W, 3] uint8)`` (tests, checks)."""
    import av

    with av.open(str(path)) as src:
        stream: Any = src.streams.video[0]
        return [(float(f.pts * stream.time_base), f.to_ndarray(format="rgb24")) for f in src.decode(stream)]
