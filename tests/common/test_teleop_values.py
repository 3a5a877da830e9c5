"""The teleop contract values: round trips through the proto, defaults from the skill registry, one-line errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.codec import encode_tensor
from services.common.errors import DecodeError, ValidationError
from services.common.proto_gen.dexmode.v1 import robot_pb2
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL
from services.common.teleop import TELEOP_GROUPS, Feedback, Pedals, TeleopCommand, TeleopTargets


def _feedback(images: dict | None = None) -> Feedback:
    rng = np.random.default_rng(0)
    tactile = np.zeros(emb.TACTILE_DIM, np.float32)
    tactile[0:3] = (1.0, 0.0, 0.0)  # left thumb pressed (|f| = 1 N), everything else free
    return Feedback(
        step=12, timestamp=0.24, state=rng.normal(size=emb.STATE_DIM).astype(np.float32),
        force=rng.normal(size=emb.FORCE_DIM).astype(np.float32), tactile=tactile,
        hand_sources=("teleop", "copilot"), acked_seq=7, estop=False, images=images or {},
    )  # fmt: skip


def test_groups_match_the_embodiment() -> None:
    assert dict(TELEOP_GROUPS) == {"arm": 14, "hand": 44, "body": 5}


def test_teleop_command_round_trip() -> None:
    targets = TeleopTargets(arm=np.full(14, 0.1, np.float32), body=np.arange(5, dtype=np.float32))
    cmd = TeleopCommand(seq=3, targets=targets, pedals=Pedals(right=True, skill="rotate", axis="z-"),
                        timestamp=1.5, operator_id="op")  # fmt: skip
    back = TeleopCommand.from_proto(robot_pb2.TeleopCommand.FromString(cmd.to_proto().SerializeToString()))
    assert (back.seq, back.timestamp, back.operator_id, back.pedals) == (3, 1.5, "op", cmd.pedals)
    assert back.targets.hand is None  # an unset group stays unset: it keeps its previous target
    assert back.targets.arm is not None and back.targets.arm.dtype == np.float32
    assert np.array_equal(back.targets.arm, targets.arm) and np.array_equal(back.targets.body, targets.body)


def test_command_without_pedals_carries_none_and_empty_pedals_take_the_defaults() -> None:
    assert TeleopCommand.from_proto(robot_pb2.TeleopCommand(seq=1)).pedals is None
    msg = robot_pb2.TeleopCommand(seq=1, pedals=robot_pb2.PedalState(left_copilot=True))
    pedals = TeleopCommand.from_proto(msg).pedals
    assert pedals == Pedals(left=True, skill=DEFAULT_SKILL, axis=DEFAULT_AXIS)
    assert pedals.pressed() == {"left": True, "right": False}
    assert Pedals() == Pedals(False, False, "hold", "z+")


def test_feedback_round_trip_with_and_without_frames() -> None:
    frame = np.full((24, 32, 3), 128, np.uint8)
    fb = _feedback({"head_left": frame})
    msg = fb.to_proto()
    assert list(msg.contacts) == [True] + [False] * 9  # recomputed from tactile at the wire
    assert msg.images["head_left"].encoding == msg.images["head_left"].JPEG
    back = Feedback.from_proto(robot_pb2.RobotFeedback.FromString(msg.SerializeToString()))
    assert (back.step, back.timestamp, back.acked_seq, back.estop) == (12, 0.24, 7, False)
    assert back.hand_sources == ("teleop", "copilot")
    for name in ("state", "force", "tactile"):
        assert np.array_equal(getattr(back, name), getattr(fb, name))
    assert back.contacts() == fb.contacts()
    assert back.images["head_left"].shape == frame.shape
    assert np.abs(back.images["head_left"].astype(int) - 128).max() <= 2  # JPEG of a flat frame
    assert not fb.to_proto(with_images=False).images
    assert (back.episode_id, back.sim_state) == ("", b"")  # no episode, not a sim
    assert back.jpeg == {"head_left": msg.images["head_left"].data}  # the frame's bytes as they came


def test_a_relay_keeps_the_frames_jpeg_without_decoding_them() -> None:
    msg = _feedback({"head_left": np.full((24, 32, 3), 90, np.uint8)}).to_proto()
    relayed = Feedback.from_proto(msg, decode_frames=False)
    assert relayed.images == {} and relayed.jpeg == {"head_left": msg.images["head_left"].data}
    assert relayed.jpeg["head_left"][:2] == b"\xff\xd8"  # a JPEG start-of-image marker


def test_feedback_carries_the_episode_and_the_privileged_sim_state() -> None:
    state = np.array([0.5, -1.25, 3.0], "<f8")
    fb = dataclasses.replace(_feedback(), step=-1, episode_id="ep-1", sim_state=state.tobytes())
    back = Feedback.from_proto(robot_pb2.RobotFeedback.FromString(fb.to_proto().SerializeToString()))
    assert (back.step, back.episode_id) == (-1, "ep-1")  # step -1: the episode's initial state
    assert np.array_equal(np.frombuffer(back.sim_state, "<f8"), state)


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (robot_pb2.TeleopCommand(arm=encode_tensor(np.zeros(13, np.float32))), "arm"),
        (robot_pb2.TeleopCommand(hand=encode_tensor(np.full(44, np.nan, np.float32))), "hand"),
        (robot_pb2.TeleopCommand(body=encode_tensor(np.zeros((5, 1), np.float32))), "body"),
        (robot_pb2.TeleopCommand(pedals=robot_pb2.PedalState(skill="dance")), "pedals.skill"),
    ],
)
def test_bad_command_is_a_one_line_decode_error(msg, field: str) -> None:
    with pytest.raises(DecodeError) as err:
        TeleopCommand.from_proto(msg)
    assert err.value.field.startswith(field) and "\n" not in str(err.value)


def test_unknown_pedal_skill_names_the_choices() -> None:
    with pytest.raises(DecodeError, match=r"pedals.skill: expected 'hold' or 'rotate', got 'dance'"):
        Pedals.from_proto(robot_pb2.PedalState(skill="dance"))
    with pytest.raises(ValidationError, match="pedals.skill"):
        Pedals(skill="dance")


def test_bad_values_are_one_line_validation_errors() -> None:
    with pytest.raises(ValidationError, match=r"^arm: expected shape \[14\], got \[13\]$"):
        TeleopTargets(arm=np.zeros(13))
    bad = _feedback().to_proto()
    del bad.hand_sources[:]
    with pytest.raises(DecodeError, match="^hand_sources: expected 2 entries, got 0$"):
        Feedback.from_proto(bad)
    bad = _feedback().to_proto()
    bad.state.data = bad.state.data[:-4]
    with pytest.raises(DecodeError, match="state"):
        Feedback.from_proto(bad)
    bad = _feedback().to_proto()
    bad.sim_state = b"\0" * 12
    with pytest.raises(DecodeError, match=r"^sim_state: expected float64 values \(a multiple of 8 bytes\), got 12$"):
        Feedback.from_proto(bad)
