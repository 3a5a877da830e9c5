"""Typed values used inside every service (DESIGN §2, STYLE §2): shapes checked on construction.

Dicts and protos exist only at the edge; ``to_proto``/``from_proto`` convert there.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from services.common import embodiment as emb
from services.common.arrays import frozen_array
from services.common.codec import decode_images, decode_tensor, encode_images_into, encode_tensor
from services.common.errors import ValidationError
from services.common.proto_gen.dexmode.v1 import copilot_pb2, vla_pb2
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL


def _check_side(side: str) -> None:
    if side not in emb.SIDES:
        raise ValidationError("side", f"expected one of {list(emb.SIDES)}, got {side!r}")


@dataclass(frozen=True)
class Observation:
    """One robot observation in embodiment layout.

    Attributes:
        images: camera name -> ``[H, W, 3]`` uint8 frame.
        prompt: the language instruction.
        state: ``[63]`` joint positions.
        force: ``[14]`` arm joint torques.
        tactile: ``[60]`` fingertip wrenches.
        step: control tick the observation was taken at.
        timestamp: seconds on the robot's clock.
    """

    images: Mapping[str, np.ndarray]
    prompt: str
    state: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    step: int = 0
    timestamp: float = 0.0

    def __post_init__(self) -> None:
        imgs: dict[str, np.ndarray] = {}
        for name, img in self.images.items():
            cam = emb.CAMERA_ALIASES.get(name, name)
            if cam not in emb.CAMERAS:
                raise ValidationError(f"images[{name}]", f"unknown camera; expected one of {list(emb.CAMERAS)}")
            arr = np.asarray(img)
            if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
                raise ValidationError(f"images[{name}]", f"expected [H, W, 3] uint8, got {list(arr.shape)} {arr.dtype}")
            imgs[cam] = arr
        object.__setattr__(self, "images", MappingProxyType(imgs))
        object.__setattr__(self, "state", frozen_array("state", self.state, (emb.STATE_DIM,)))
        object.__setattr__(self, "force", frozen_array("force", self.force, (emb.FORCE_DIM,)))
        object.__setattr__(self, "tactile", frozen_array("tactile", self.tactile, (emb.TACTILE_DIM,)))
        if not isinstance(self.prompt, str):
            raise ValidationError("prompt", f"expected str, got {type(self.prompt).__name__}")

    def to_proto(self, image_encoding: str = "raw") -> vla_pb2.Observation:
        return self.fill_proto(vla_pb2.Observation(), image_encoding)

    def fill_proto(self, msg: vla_pb2.Observation, image_encoding: str = "raw") -> vla_pb2.Observation:
        """Write this observation into ``msg`` in place (e.g. ``request.observation``: no copy of the frames)."""
        encode_images_into(msg.images, self.images, image_encoding)
        msg.prompt, msg.step, msg.timestamp = self.prompt, self.step, self.timestamp
        msg.state.CopyFrom(encode_tensor(self.state))
        msg.force.CopyFrom(encode_tensor(self.force))
        msg.tactile.CopyFrom(encode_tensor(self.tactile))
        return msg

    @classmethod
    def from_proto(cls, msg: vla_pb2.Observation, images: Mapping[str, np.ndarray] | None = None) -> Observation:
        """Decode; every failure is a DecodeError or ValidationError naming the field.

        JPEG frames decode in parallel on the codec pool; raw frames are read-only views of the message bytes.
        ``images`` passes frames the caller already decoded (e.g. on its own executor).
        """
        if images is None:
            images = decode_images(msg.images, "observation.images")
        return cls(
            images=images,
            prompt=msg.prompt,
            state=decode_tensor(msg.state, "observation.state", shape=(emb.STATE_DIM,), finite=True),
            force=decode_tensor(msg.force, "observation.force", shape=(emb.FORCE_DIM,), finite=True),
            tactile=decode_tensor(msg.tactile, "observation.tactile", shape=(emb.TACTILE_DIM,), finite=True),
            step=int(msg.step),
            timestamp=float(msg.timestamp),
        )


@dataclass(frozen=True)
class ActionChunk:
    """A chunk of ``H`` future actions, ``[H, 64]``, answering the observation taken at ``step``.

    ``actions[k]`` is meant for tick ``step + k``.
    """

    actions: np.ndarray
    step: int = 0
    checkpoint_id: str = ""
    server_ms: float = 0.0
    expert_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))

    def __post_init__(self) -> None:
        arr = np.asarray(self.actions)
        if arr.ndim != 2 or arr.shape[1] != emb.ACTION_DIM or arr.shape[0] < 1:
            raise ValidationError("actions", f"expected [H, {emb.ACTION_DIM}], got {list(arr.shape)}")
        object.__setattr__(self, "actions", frozen_array("actions", arr, arr.shape))
        object.__setattr__(self, "expert_counts", np.asarray(self.expert_counts, dtype=np.float32).reshape(-1))

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    @property
    def trigger(self) -> np.ndarray:
        """``[H]`` IMCopilot trigger ``c``."""
        return self.actions[:, emb.TRIGGER]

    def to_proto(self) -> vla_pb2.InferResponse:
        return vla_pb2.InferResponse(
            actions=encode_tensor(self.actions),
            observation_step=self.step,
            checkpoint_id=self.checkpoint_id,
            timing=vla_pb2.ServerTiming(total_ms=self.server_ms),
            expert_counts=encode_tensor(self.expert_counts.astype(np.int64)),
        )

    @classmethod
    def from_proto(cls, msg: vla_pb2.InferResponse) -> ActionChunk:
        actions = decode_tensor(msg.actions, "actions", shape=(None, emb.ACTION_DIM), dtype="float32", finite=True)
        counts = decode_tensor(msg.expert_counts, "expert_counts") if msg.HasField("expert_counts") else np.zeros(0)
        return cls(
            actions=actions,
            step=int(msg.observation_step),
            checkpoint_id=msg.checkpoint_id,
            server_ms=float(msg.timing.total_ms),
            expert_counts=counts.astype(np.float32),
        )


@dataclass(frozen=True)
class HandObservation:
    """One hand's proprioception and touch at a copilot tick.

    Attributes:
        side: ``left`` or ``right``.
        joint_pos: ``[22]`` hand joint positions, hand joint order.
        prev_target: ``[22]`` the last commanded joint targets.
        tactile: ``[30]`` this hand's fingertip wrenches (thumb..pinky, 6 each).
        skill: the skill asked for (``hold`` | ``rotate``).
        axis: target axis for ``rotate``, e.g. ``z+``.
    """

    side: str
    joint_pos: np.ndarray
    prev_target: np.ndarray
    tactile: np.ndarray
    skill: str = DEFAULT_SKILL
    axis: str = DEFAULT_AXIS
    step: int = 0
    timestamp: float = 0.0

    def __post_init__(self) -> None:
        _check_side(self.side)
        object.__setattr__(self, "joint_pos", frozen_array("joint_pos", self.joint_pos, (emb.HAND_DOF,)))
        object.__setattr__(self, "prev_target", frozen_array("prev_target", self.prev_target, (emb.HAND_DOF,)))
        object.__setattr__(self, "tactile", frozen_array("tactile", self.tactile, (emb.TACTILE_PER_HAND,)))

    def to_proto(self) -> copilot_pb2.HandObservation:
        return copilot_pb2.HandObservation(
            side=self.side,
            skill=self.skill,
            axis=self.axis,
            joint_pos=encode_tensor(self.joint_pos),
            prev_target=encode_tensor(self.prev_target),
            tactile=encode_tensor(self.tactile),
            step=self.step,
            timestamp=self.timestamp,
        )

    @classmethod
    def from_proto(cls, msg: copilot_pb2.HandObservation) -> HandObservation:
        return cls(
            side=msg.side,
            joint_pos=decode_tensor(msg.joint_pos, "joint_pos", shape=(emb.HAND_DOF,), finite=True),
            prev_target=decode_tensor(msg.prev_target, "prev_target", shape=(emb.HAND_DOF,), finite=True),
            tactile=decode_tensor(msg.tactile, "tactile", shape=(emb.TACTILE_PER_HAND,), finite=True),
            skill=msg.skill,
            axis=msg.axis,
            step=int(msg.step),
            timestamp=float(msg.timestamp),
        )


@dataclass(frozen=True)
class HandCommand:
    """Copilot answer: ``[22]`` joint targets ``q_t`` (and the raw ``Δθ``) for one hand."""

    side: str
    target: np.ndarray
    delta: np.ndarray
    step: int = 0
    skill: str = ""
    checkpoint_id: str = ""
    server_ms: float = 0.0

    def __post_init__(self) -> None:
        _check_side(self.side)
        object.__setattr__(self, "target", frozen_array("target", self.target, (emb.HAND_DOF,)))
        object.__setattr__(self, "delta", frozen_array("delta", self.delta, (emb.HAND_DOF,)))

    def to_proto(self) -> copilot_pb2.HandCommand:
        return copilot_pb2.HandCommand(
            side=self.side,
            target=encode_tensor(self.target),
            delta=encode_tensor(self.delta),
            step=self.step,
            skill=self.skill,
            checkpoint_id=self.checkpoint_id,
            server_ms=self.server_ms,
        )

    @classmethod
    def from_proto(cls, msg: copilot_pb2.HandCommand) -> HandCommand:
        return cls(
            side=msg.side,
            target=decode_tensor(msg.target, "target", shape=(emb.HAND_DOF,), finite=True),
            delta=decode_tensor(msg.delta, "delta", shape=(emb.HAND_DOF,), finite=True),
            step=int(msg.step),
            skill=msg.skill,
            checkpoint_id=msg.checkpoint_id,
            server_ms=float(msg.server_ms),
        )
