"""Values of the VLA service that its server and its clients share: metadata, and a synthetic observation.

Neither side imports the other: the server builds ``VlaMetadata`` and answers ``GetMetadata`` with it;
clients read it back with ``from_proto``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from services.common import embodiment as emb
from services.common.proto_gen.dexmode.v1 import vla_pb2
from services.common.types import Observation


@dataclass(frozen=True)
class VlaMetadata:
    """What a VLA server serves (``GetMetadata``)."""

    action_names: tuple[str, ...]
    state_names: tuple[str, ...]
    horizon: int
    cameras: tuple[str, ...]
    image_height: int
    image_width: int
    checkpoint_id: str
    preset: str
    default_num_steps: int
    max_prompt_tokens: int
    control_hz: int
    ablations: Mapping[str, bool] = field(default_factory=dict)

    @classmethod
    def from_proto(cls, msg: vla_pb2.GetMetadataResponse) -> VlaMetadata:
        return cls(
            action_names=tuple(msg.action_names),
            state_names=tuple(msg.state_names),
            horizon=int(msg.horizon),
            cameras=tuple(msg.cameras),
            image_height=int(msg.image_height),
            image_width=int(msg.image_width),
            checkpoint_id=msg.checkpoint_id,
            preset=msg.preset,
            default_num_steps=int(msg.default_num_steps),
            max_prompt_tokens=int(msg.max_prompt_tokens),
            control_hz=int(msg.control_hz),
            ablations=dict(msg.ablations),
        )

    def to_proto(self) -> vla_pb2.GetMetadataResponse:
        return vla_pb2.GetMetadataResponse(
            action_names=list(self.action_names),
            state_names=list(self.state_names),
            horizon=self.horizon,
            cameras=list(self.cameras),
            image_height=self.image_height,
            image_width=self.image_width,
            checkpoint_id=self.checkpoint_id,
            preset=self.preset,
            ablations=dict(self.ablations),
            default_num_steps=self.default_num_steps,
            max_prompt_tokens=self.max_prompt_tokens,
            control_hz=self.control_hz,
        )


def synthetic_observation(seed: int = 0, prompt: str = "pick up the cube", image_size: int = 224) -> Observation:
    """A valid observation for pings, warm-up, tests and benchmarks.

    Frames are camera-like (a random colour gradient plus sensor noise), so JPEG sizes and codec times
    resemble real ones; joints and sensors are small random values. The same seed gives the same frames.
    """
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.0, 1.0, image_size, dtype=np.float32)

    def frame() -> np.ndarray:
        lo, hi = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
        mix = (ramp[:, None, None] + ramp[None, :, None]) / 2  # [S, S, 1] diagonal gradient
        img = lo + (hi - lo) * mix + rng.normal(0, 6, (image_size, image_size, 3))
        return np.clip(img, 0, 255).astype(np.uint8)

    return Observation(
        images={c: frame() for c in emb.VLA_CAMERAS},
        prompt=prompt,
        state=rng.uniform(-0.5, 0.5, emb.STATE_DIM).astype(np.float32),
        force=rng.normal(0, 1, emb.FORCE_DIM).astype(np.float32),
        tactile=rng.normal(0, 0.1, emb.TACTILE_DIM).astype(np.float32),
        step=seed,
    )
