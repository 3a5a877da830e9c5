"""Read a LeRobotDataset v3.0 (ours, or any with the same features through a key map) into training samples.

A sample is one tick ``k`` of one episode: the three VLA views at ``k`` (resized to the preset's square
size, as serving does), state/force/tactile at ``k`` (normalised), the next ``H`` commanded actions
``k … k+H-1`` as the target chunk (the episode's last action repeats past its end, normalised) and the
loss mask of that chunk.

The loss mask drops a hand's 22 dims at chunk step ``j`` when the trigger is up there (``action[63] > 0.5``)
and ``hand_source`` says the copilot commanded that hand on that tick: what IMCopilot did is not imitated
(DESIGN §6). A dataset without ``hand_source`` masks the right hand while the trigger is up (the copilot's
hand in our tasks). Everything else, the trigger included, is always a target.

Videos are decoded with PyAV per episode (seek to the episode's ``from_timestamp``, keep its frames),
resized once and cached in memory as uint8, so a small dataset is decoded once per run.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float, Int, UInt8
from torch import Tensor

from services.common import embodiment as emb
from services.common.datasets import features as ft
from services.common.errors import DexmodeError
from services.vla_server.normalize import NormStats

STREAMS = {"state": "observation.state", "force": "observation.force", "tactile": "observation.tactile"}
"""NormStats stream -> our feature key (``actions`` is ``action``)."""
COPILOT = ft.HAND_SOURCE_CODES["copilot"]
HAND_SLICES = (emb.LEFT_HAND, emb.RIGHT_HAND)
"""The 22 action dims of each hand, in ``hand_source`` column order (left, right)."""


class DatasetError(DexmodeError):
    """The dataset cannot train this model (a missing feature, a shape mismatch, a bad key map)."""


@dataclass(frozen=True)
class Sample:
    """One training sample (normalised vectors, uint8 images)."""

    images: UInt8[Tensor, "v 3 s s"]
    tokens: Int[Tensor, " l"]
    token_mask: Bool[Tensor, " l"]
    state: Float[Tensor, " 63"]
    force: Float[Tensor, " 14"]
    tactile: Float[Tensor, " 60"]
    actions: Float[Tensor, "h 64"]
    loss_mask: Float[Tensor, "h 64"]
    index: int


@dataclass
class Episode:
    """One episode's columns (raw units) and where its video frames live."""

    index: int
    prompt: str
    vectors: dict[str, np.ndarray]  # our key -> [T, dim]
    hand_source: np.ndarray | None  # [T, 2]
    videos: dict[str, tuple[Path, float]]  # camera -> (mp4, from_timestamp)

    @property
    def length(self) -> int:
        return len(self.vectors["action"])


def loss_mask(chunk: np.ndarray, hand_source: np.ndarray | None) -> np.ndarray:
    """``[H, 64]`` ones, zero on a hand's 22 dims where ``c > 0.5`` and the copilot commanded that hand."""
    mask = np.ones_like(chunk, dtype=np.float32)
    up = chunk[:, emb.TRIGGER] > 0.5
    for side, dims in enumerate(HAND_SLICES):
        copilot = hand_source[:, side] == COPILOT if hand_source is not None else np.full(len(chunk), side == 1)
        mask[up & copilot, dims] = 0.0
    return mask


def load_key_map(value: str | None) -> dict[str, str]:
    """``--key-map``: inline JSON or a JSON file, ``{"their feature": "our feature"}``."""
    if not value:
        return {}
    text = Path(value).read_text() if Path(value).is_file() else value
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"--key-map is neither a JSON file nor JSON ({exc.msg})") from None
    if not isinstance(doc, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in doc.items()):
        raise DatasetError('--key-map must map feature names to feature names: {"theirs": "ours"}')
    return doc


class LeRobotSource:
    """A LeRobotDataset directory seen through a key map: ``info``, ``stats`` and episodes in our names."""

    def __init__(self, root: str | Path, key_map: dict[str, str] | None = None) -> None:
        self.root = Path(root)
        if not (self.root / "meta/info.json").is_file():
            raise DatasetError(f"{self.root} is not a LeRobotDataset (no meta/info.json)")
        self.info = json.loads((self.root / "meta/info.json").read_text())
        self.theirs = {ours: theirs for theirs, ours in (key_map or {}).items()}  # our key -> their key
        self.features = {self.ours(k): v for k, v in self.info["features"].items()}
        self.fps = float(self.info["fps"])

    def ours(self, their_key: str) -> str:
        return next((o for o, t in self.theirs.items() if t == their_key), their_key)

    def key(self, our_key: str) -> str:
        return self.theirs.get(our_key, our_key)

    def check(self, cfg: Any) -> None:
        """One line naming the first feature that does not fit ``cfg`` (a ModelConfig)."""
        need = {"observation.state": cfg.state_dim, "action": cfg.action_dim}
        if cfg.use_force:
            need["observation.force"] = cfg.force_dim
        if cfg.use_tactile:
            need["observation.tactile"] = cfg.tactile_dim
        for key, dim in need.items():
            if key not in self.features:
                raise DatasetError(f"dataset has no feature {key} (preset {cfg.name} needs [{dim}]); see --key-map")
            shape = list(self.features[key]["shape"])
            if shape != [dim]:
                raise DatasetError(f"feature {key}: dataset has shape {shape}, preset {cfg.name} expects [{dim}]")
        for cam in emb.VLA_CAMERAS[: cfg.num_views]:
            spec = self.features.get(ft.CAMERA_KEYS[cam])
            if spec is None or spec.get("dtype") != "video":
                raise DatasetError(f"dataset has no video feature {ft.CAMERA_KEYS[cam]}; see --key-map")

    def norm_stats(self) -> NormStats:
        """Mean/std from ``meta/stats.json`` with the serving floors; absent force/tactile stay identity."""
        from services.vla_server import normalize

        doc = json.loads((self.root / "meta/stats.json").read_text())
        doc = {self.ours(k): v for k, v in doc.items()}
        base = NormStats.identity()
        mean, std = dict(base.mean), dict(base.std)
        for stream, key in {**STREAMS, "actions": "action"}.items():
            if key in doc:
                mean[stream] = np.asarray(doc[key]["mean"], np.float32).reshape(-1)
                floor = normalize._STD_FLOOR[stream]  # the floors NormStats.fit applies
                std[stream] = np.maximum(np.asarray(doc[key]["std"], np.float32).reshape(-1), floor)
        mean["actions"][emb.TRIGGER], std["actions"][emb.TRIGGER] = 0.5, 0.5  # c in [0, 1] -> [-1, 1]
        return NormStats(mean, std)

    def episodes(self) -> list[Episode]:
        """Every episode, in episode-index order (parquet via pyarrow)."""
        import pyarrow.parquet as pq

        meta = pq.read_table(sorted((self.root / "meta/episodes").rglob("*.parquet"))).to_pylist()
        data = pq.read_table(sorted((self.root / "data").rglob("*.parquet")))
        keys = [k for k in (*STREAMS.values(), "action", ft.HAND_SOURCE_KEY) if self.key(k) in data.column_names]
        cols = {k: _fixed(data.column(self.key(k))) for k in keys}
        ep_col = np.asarray(data.column(self.key("episode_index")).to_numpy()).reshape(-1)
        frame_col = np.asarray(data.column(self.key("frame_index")).to_numpy()).reshape(-1)
        out = []
        for row in sorted(meta, key=lambda r: r["episode_index"]):
            sel = np.flatnonzero(ep_col == row["episode_index"])
            sel = sel[np.argsort(frame_col[sel], kind="stable")]
            vectors = {k: v[sel].astype(np.float32) for k, v in cols.items() if k != ft.HAND_SOURCE_KEY}
            hs = cols[ft.HAND_SOURCE_KEY][sel] if ft.HAND_SOURCE_KEY in cols else None
            out.append(Episode(int(row["episode_index"]), _prompt(row), vectors, hs, self._videos(row)))
        return out

    def _videos(self, row: dict) -> dict[str, tuple[Path, float]]:
        out = {}
        for cam, ours in ft.CAMERA_KEYS.items():
            theirs = self.key(ours)
            if f"videos/{theirs}/file_index" not in row:
                continue
            rel = self.info["video_path"].format(
                video_key=theirs,
                chunk_index=row[f"videos/{theirs}/chunk_index"],
                file_index=row[f"videos/{theirs}/file_index"],
            )
            out[cam] = (self.root / rel, float(row[f"videos/{theirs}/from_timestamp"]))
        return out


def _fixed(column: Any) -> np.ndarray:
    """A (fixed-size) list column as ``[N, dim]``."""
    arr = column.combine_chunks()
    n = len(arr)
    return np.asarray(arr.flatten().to_numpy(zero_copy_only=False)).reshape(n, -1)


def _prompt(row: dict) -> str:
    tasks = row.get("tasks") or [""]
    return str(tasks[0])


def decode_episode_frames(path: Path, start_s: float, n: int, fps: float, size: int) -> UInt8[Tensor, "n 3 s s"]:
    """Frames ``start_s + i/fps`` for ``i < n`` of an MP4, resized as serving does, uint8 (last frame held)."""
    import av

    from services.vla_server.model.observation import preprocess_image

    frames: list[Tensor | None] = [None] * n
    with av.open(str(path)) as src:
        stream = src.streams.video[0]
        src.seek(int(start_s / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in src.decode(stream):
            i = round((float(frame.pts * stream.time_base) - start_s) * fps)
            if i >= n:
                break
            if i >= 0:
                x = preprocess_image(frame.to_ndarray(format="rgb24"), size)
                frames[i] = ((x + 1.0) * 127.5).round().to(torch.uint8)
    last = next((f for f in frames if f is not None), None)
    if last is None:
        raise DatasetError(f"{path}: no frames at {start_s:.3f} s")
    for i, f in enumerate(frames):
        frames[i] = last = f if f is not None else last
    return torch.stack(frames)  # type: ignore[arg-type]


class TrainDataset:
    """Samples of the given episodes (every ``stride``-th tick); video frames cached per episode."""

    def __init__(
        self,
        source: LeRobotSource,
        episodes: list[Episode],
        cfg: Any,
        norm: NormStats,
        tokenizer: Any,
        stride: int = 1,
        cache_episodes: int = 256,
    ) -> None:
        from services.vla_server.model.tokenizer import encode_batch

        self.source, self.episodes, self.cfg, self.norm, self.stride = source, episodes, cfg, norm, stride
        self.items = [(e, k) for e, ep in enumerate(episodes) for k in range(0, ep.length, stride)]
        prompts = sorted({ep.prompt for ep in episodes})
        tokens, masks = encode_batch(tokenizer, prompts)
        self.prompt_tokens = {p: (tokens[i], masks[i]) for i, p in enumerate(prompts)}
        self._frames: OrderedDict[int, dict[str, Tensor]] = OrderedDict()
        self._cache_episodes = cache_episodes

    def __len__(self) -> int:
        return len(self.items)

    def frames(self, e: int) -> dict[str, Tensor]:
        """Camera -> ``[T, 3, S, S]`` uint8 for episode ``e`` (LRU cache of decoded episodes)."""
        if e in self._frames:
            self._frames.move_to_end(e)
            return self._frames[e]
        ep, size = self.episodes[e], self.cfg.vision.image_size
        got = {
            cam: decode_episode_frames(path, start, ep.length, self.source.fps, size)
            for cam, (path, start) in ep.videos.items()
        }
        self._frames[e] = got
        if len(self._frames) > self._cache_episodes:
            self._frames.popitem(last=False)
        return got

    def __getitem__(self, i: int) -> Sample:
        e, k = self.items[i]
        ep, h = self.episodes[e], self.cfg.action_horizon
        idx = np.minimum(np.arange(k, k + h), ep.length - 1)
        chunk = ep.vectors["action"][idx]
        hs = ep.hand_source[idx] if ep.hand_source is not None else None
        frames = self.frames(e)
        images = torch.stack([frames[c][k] for c in emb.VLA_CAMERAS[: self.cfg.num_views]])  # check() ensured them
        tokens, token_mask = self.prompt_tokens[ep.prompt]

        def vec(stream: str, key: str, dim: int) -> Tensor:
            raw = ep.vectors[key][k] if key in ep.vectors else np.zeros(dim, np.float32)
            return torch.from_numpy(self.norm.normalize(stream, raw))

        return Sample(
            images=images, tokens=tokens, token_mask=token_mask,
            state=vec("state", STREAMS["state"], emb.STATE_DIM),
            force=vec("force", STREAMS["force"], emb.FORCE_DIM),
            tactile=vec("tactile", STREAMS["tactile"], emb.TACTILE_DIM),
            actions=torch.from_numpy(self.norm.normalize("actions", chunk)),
            loss_mask=torch.from_numpy(loss_mask(chunk, hs)), index=i,
        )  # fmt: skip
