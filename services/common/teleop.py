"""The teleop contract (DESIGN §3): operator commands in, robot feedback out, as typed values.

``RobotGatewayService.Teleop`` carries :class:`TeleopCommand` one way and :class:`Feedback` the other; both
sides (the robot gateway, an operator station) build and read these values and convert only at the wire with
``to_proto``/``from_proto``. Nothing here imports a service, so every floor above ``services.common`` can use it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from services.common import embodiment as emb
from services.common.codec import decode_images, decode_tensor, encode_images_into, encode_tensor
from services.common.errors import DecodeError, ValidationError
from services.common.proto_gen.dexmode.v1 import robot_pb2, tensor_pb2
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL, SKILL_NAMES

TELEOP_GROUPS: Mapping[str, int] = {"arm": 2 * emb.ARM_DOF, "hand": 2 * emb.HAND_DOF, "body": len(emb.BODY_JOINTS)}
"""Operator target groups and their sizes, in embodiment layout: arm [14], hand [44], body [5]."""

FEEDBACK_JPEG_QUALITY = 75
"""Camera frames travel to the operator as JPEG at this quality (they are low rate and only looked at)."""


def _skill_choices() -> str:
    return " or ".join(repr(s) for s in sorted(SKILL_NAMES))


def _group(name: str, value: np.ndarray | None) -> None:
    if value is not None and np.shape(value) != (TELEOP_GROUPS[name],):
        raise ValidationError(name, f"expected shape [{TELEOP_GROUPS[name]}], got {list(np.shape(value))}")


@dataclass(frozen=True)
class TeleopTargets:
    """The operator's latest targets; a group never set is None (keeps its previous target).

    Attributes:
        arm: ``[14]`` arm joint targets, left then right, or None.
        hand: ``[44]`` hand joint targets, left then right, or None.
        body: ``[5]`` neck and torso joint targets, or None.
    """

    arm: np.ndarray | None = None
    hand: np.ndarray | None = None
    body: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in TELEOP_GROUPS:
            _group(name, getattr(self, name))


@dataclass(frozen=True)
class Pedals:
    """Pedal state: a pressed side hands that hand's fingers to the copilot.

    Attributes:
        left / right: the pedal of that side is pressed.
        skill: the skill to engage while pressed (a name in :data:`~services.common.skills.SKILL_NAMES`).
        axis: the skill's target axis, e.g. ``z+``.
    """

    left: bool = False
    right: bool = False
    skill: str = DEFAULT_SKILL
    axis: str = DEFAULT_AXIS

    def __post_init__(self) -> None:
        if self.skill not in SKILL_NAMES:
            raise ValidationError("pedals.skill", f"expected {_skill_choices()}, got {self.skill!r}")

    def pressed(self) -> dict[str, bool]:
        return {"left": self.left, "right": self.right}

    def to_proto(self) -> robot_pb2.PedalState:
        return robot_pb2.PedalState(left_copilot=self.left, right_copilot=self.right, skill=self.skill, axis=self.axis)

    @classmethod
    def from_proto(cls, msg: robot_pb2.PedalState) -> Pedals:
        """Decode; an empty skill or axis takes the default, an unknown skill is a DecodeError."""
        if msg.skill and msg.skill not in SKILL_NAMES:
            raise DecodeError("pedals.skill", f"expected {_skill_choices()}, got {msg.skill!r}")
        return cls(msg.left_copilot, msg.right_copilot, msg.skill or DEFAULT_SKILL, msg.axis or DEFAULT_AXIS)


@dataclass(frozen=True)
class TeleopCommand:
    """One operator command: the groups it sets, and the pedals when it carries them.

    Attributes:
        seq: the operator's sequence number; feedback acknowledges the newest one seen.
        targets: the groups this command sets (unset groups are None).
        pedals: the pedal state, or None when the command does not carry one (the previous state holds).
        timestamp: seconds on the operator's clock.
        operator_id: who sent it.
    """

    seq: int = 0
    targets: TeleopTargets = field(default_factory=TeleopTargets)
    pedals: Pedals | None = None
    timestamp: float = 0.0
    operator_id: str = ""

    def to_proto(self) -> robot_pb2.TeleopCommand:
        msg = robot_pb2.TeleopCommand(seq=self.seq, timestamp=self.timestamp, operator_id=self.operator_id)
        for name in TELEOP_GROUPS:
            value = getattr(self.targets, name)
            if value is not None:
                getattr(msg, name).CopyFrom(encode_tensor(np.asarray(value, dtype=np.float32)))
        if self.pedals is not None:
            msg.pedals.CopyFrom(self.pedals.to_proto())
        return msg

    @classmethod
    def from_proto(cls, msg: robot_pb2.TeleopCommand) -> TeleopCommand:
        """Decode the groups that are set (shape and finiteness checked, float32) and the pedals."""
        groups: dict[str, np.ndarray | None] = {}
        for name, dim in TELEOP_GROUPS.items():
            if msg.HasField(name):  # type: ignore[arg-type]
                groups[name] = decode_tensor(getattr(msg, name), name, shape=(dim,), finite=True).astype(np.float32)
            else:
                groups[name] = None
        pedals = Pedals.from_proto(msg.pedals) if msg.HasField("pedals") else None
        return cls(int(msg.seq), TeleopTargets(**groups), pedals, float(msg.timestamp), msg.operator_id)


@dataclass(frozen=True)
class Feedback:
    """What the operator sees after a tick.

    Attributes:
        step: the control tick.
        timestamp: seconds on the robot's clock.
        state: ``[63]`` measured joint positions.
        force: ``[14]`` measured arm joint torques.
        tactile: ``[60]`` fingertip wrenches, left thumb..right pinky, 6 each.
        hand_sources: who commanded each hand (left, right): ``vla`` | ``copilot`` | ``teleop`` | ``hold``.
        acked_seq: the newest operator ``seq`` the robot has merged.
        estop: the e-stop is engaged.
        images: camera name -> ``[H, W, 3]`` uint8 frame: the operator's cameras (stereo head), newest first
            rendered; empty when there are none.
        episode_id: the running episode ("" between episodes).
        sim_state: the simulator's full state after the tick (``mjSTATE_INTEGRATION``), float64 little-endian
            bytes, for a virtual operator to mirror; empty for non-sim backends.
        jpeg: camera name -> the frame's JPEG bytes as they arrived (decoded: from ``from_proto`` only), so a
            relay can pass them on without decoding and encoding them again.
    """

    step: int
    timestamp: float
    state: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    hand_sources: tuple[str, str]
    acked_seq: int
    estop: bool
    images: Mapping[str, np.ndarray] = field(default_factory=dict)
    episode_id: str = ""
    sim_state: bytes = b""
    jpeg: Mapping[str, bytes] = field(default_factory=dict)

    def contacts(self, threshold_n: float = 0.5) -> list[bool]:
        """``[10]`` fingertip in contact (force norm above ``threshold_n``), left thumb..right pinky."""
        f = np.asarray(self.tactile).reshape(len(emb.FINGERTIPS), len(emb.WRENCH_AXES))[:, :3]
        return [bool(x) for x in np.linalg.norm(f, axis=1) > threshold_n]

    def to_proto(self, with_images: bool = True) -> robot_pb2.RobotFeedback:
        """One ``RobotFeedback``; ``with_images`` adds the frames as JPEG (send them only when they are new)."""
        msg = robot_pb2.RobotFeedback(
            step=self.step, timestamp=self.timestamp, state=encode_tensor(self.state), force=encode_tensor(self.force),
            tactile=encode_tensor(self.tactile), contacts=self.contacts(), hand_sources=list(self.hand_sources),
            acked_seq=self.acked_seq, estop=self.estop, episode_id=self.episode_id, sim_state=self.sim_state,
        )  # fmt: skip
        if with_images and self.images:
            encode_images_into(msg.images, self.images, "jpeg", FEEDBACK_JPEG_QUALITY)
        return msg

    @classmethod
    def from_proto(cls, msg: robot_pb2.RobotFeedback, decode_frames: bool = True) -> Feedback:
        """Decode; every failure is a DecodeError naming the field (``contacts`` are recomputed from ``tactile``).

        ``decode_frames`` False leaves ``images`` empty and keeps only the frames' JPEG bytes (``jpeg``).
        """
        if len(msg.hand_sources) != len(emb.SIDES):
            raise DecodeError("hand_sources", f"expected {len(emb.SIDES)} entries, got {len(msg.hand_sources)}")
        if len(msg.sim_state) % 8:
            raise DecodeError("sim_state", f"expected float64 values (a multiple of 8 bytes), got {len(msg.sim_state)}")
        return cls(
            step=int(msg.step),
            timestamp=float(msg.timestamp),
            state=decode_tensor(msg.state, "state", shape=(emb.STATE_DIM,), finite=True),
            force=decode_tensor(msg.force, "force", shape=(emb.FORCE_DIM,), finite=True),
            tactile=decode_tensor(msg.tactile, "tactile", shape=(emb.TACTILE_DIM,), finite=True),
            hand_sources=(msg.hand_sources[0], msg.hand_sources[1]),
            acked_seq=int(msg.acked_seq),
            estop=bool(msg.estop),
            images=decode_images(msg.images, "images") if decode_frames else {},
            episode_id=msg.episode_id,
            sim_state=bytes(msg.sim_state),
            jpeg={k: bytes(m.data) for k, m in msg.images.items() if m.encoding == tensor_pb2.Image.JPEG},
        )
