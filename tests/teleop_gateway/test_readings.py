"""The device protocol's messages: every PROTOCOL field checked, one-line errors naming it, and the inverse."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.common import embodiment as emb
from services.common.errors import DecodeError, ValidationError
from services.common.teleop import Pedals
from services.teleop_gateway.readings import (
    Hello,
    Reading,
    SeqGuard,
    decode_frame,
    encode_frame,
    head_quaternion,
    head_yaw_pitch,
    hello_to_message,
    parse_message,
    reading_to_message,
)


def _reading_msg(**overrides: object) -> dict:
    msg = {
        "type": "reading", "seq": 3, "t": 1.25,
        "arm": {"left": [0.1] * 7, "right": [-0.2] * 7},
        "glove": {"left": [0.5] * 22, "right": list(range(22))},
        "head": [1.0, 0.0, 0.0, 0.0],
        "pedals": {"left": True, "right": False, "skill": "rotate", "axis": "z-"},
    }  # fmt: skip
    msg.update(overrides)
    return msg


def test_a_full_reading_parses_to_typed_values() -> None:
    r = parse_message(_reading_msg())
    assert isinstance(r, Reading)
    assert (r.seq, r.t) == (3, 1.25)
    assert set(r.arm) == set(r.glove) == {"left", "right"}
    assert r.arm["left"].dtype == np.float64 and r.arm["left"].shape == (emb.ARM_DOF,)
    assert np.array_equal(r.glove["right"], np.arange(22.0))
    assert r.pedals == Pedals(left=True, right=False, skill="rotate", axis="z-")


def test_every_group_but_type_seq_t_is_optional() -> None:
    r = parse_message({"type": "reading", "seq": 0, "t": 0})
    assert isinstance(r, Reading)
    assert (r.arm, r.glove, r.head, r.pedals) == ({}, {}, None, None)
    one = parse_message({"type": "reading", "seq": 1, "t": 0.5, "glove": {"right": [0.0] * 22}})
    assert isinstance(one, Reading) and set(one.glove) == {"right"} and not one.arm


def test_pedals_take_the_default_skill_and_axis() -> None:
    r = parse_message(_reading_msg(pedals={"left": False, "right": True}))
    assert isinstance(r, Reading) and r.pedals == Pedals(left=False, right=True)


def test_hello_defaults_and_fields() -> None:
    assert parse_message({"type": "hello", "station": "s1", "device": "exo"}) == Hello("s1", "exo")
    full = {"type": "hello", "station": "s1", "device": "vr", "operator": "alice.b-2", "feedback": True,
            "images": True, "privileged": False}  # fmt: skip
    hello = parse_message(full)
    assert hello == Hello("s1", "vr", "alice.b-2", True, True, False)
    assert isinstance(hello, Hello) and hello_to_message(hello) == full


@pytest.mark.parametrize(
    ("msg", "error"),
    [
        (_reading_msg(glove={"left": [0.0] * 21}), "glove.left: expected 22 numbers, got 21"),
        (_reading_msg(arm={"right": [0.0] * 8}), "arm.right: expected 7 numbers, got 8"),
        (_reading_msg(arm={"left": "fast"}), "arm.left: expected 7 numbers, got the string 'fast'"),
        (_reading_msg(arm={"left": [0.0, True] + [0.0] * 5}), "arm.left[1]: expected a number, got bool"),
        (_reading_msg(arm={"left": [0.0] * 6 + ["1"]}), "arm.left[6]: expected a number, got the string '1'"),
        (_reading_msg(arm={"left": [0.0, 0.0, math.nan] + [0.0] * 4}), "arm.left[2]: expected a finite number"),
        (_reading_msg(glove={"right": [math.inf] * 22}), "glove.right[0]: expected a finite number, got inf"),
        (_reading_msg(glove={"middle": [0.0] * 22}), "glove.middle: unknown side; expected 'left' or 'right'"),
        (_reading_msg(arm=[0.0] * 7), "arm: expected a map of sides, got a list of 7"),
        (_reading_msg(head=[1.0, 0.0, 0.0]), "head: expected 4 numbers, got 3"),
        (_reading_msg(head=[0.0, 0.0, 0.0, 0.0]), "head: the quaternion has zero norm"),
        (_reading_msg(pedals={"left": True, "right": False, "skill": "spin"}), "pedals.skill: expected"),
        (_reading_msg(pedals={"left": True, "right": False, "axis": "w+"}), "pedals.axis: expected one of"),
        (_reading_msg(pedals={"left": True}), "pedals.right: missing"),
        (_reading_msg(pedals={"left": 1, "right": False}), "pedals.left: expected true or false, got int"),
        (_reading_msg(pedals={"left": True, "right": False, "foot": 1}), "foot: not a field of the pedals"),
        (_reading_msg(pedals=[True, False]), "pedals: expected a map, got a list of 2"),
        (_reading_msg(gloves={}), "gloves: not a field of a reading (did you mean 'glove'?)"),
        (_reading_msg(seq=1.0), "seq: expected an integer, got float"),
        (_reading_msg(seq=True), "seq: expected an integer, got bool"),
        (_reading_msg(t=math.inf), "t: expected a finite number, got inf"),
        (_reading_msg(t="now"), "t: expected a number, got the string 'now'"),
        ({"type": "reading", "t": 0.0}, "seq: missing"),
        ({"type": "reading", "seq": 1}, "t: missing"),
        ({"seq": 1, "t": 0.0}, "type: missing; expected 'hello' or 'reading'"),
        ({"type": "feedback"}, "type: expected 'hello' or 'reading', got 'feedback'"),
        ({"type": "hello", "device": "exo"}, "station: missing"),
        ({"type": "hello", "station": "", "device": "exo"}, "station: expected a non-empty string"),
        ({"type": "hello", "station": "s", "device": "exo", "operator": "../etc"}, "operator: '../etc' is not"),
        ({"type": "hello", "station": "s", "device": "exo", "feedback": "yes"}, "feedback: expected true or false"),
        ({"type": "hello", "station": "s", "device": "exo", "seq": 1}, "seq: not a field of a hello"),
        ([1, 2], "message: expected a map, got a list of 2"),
    ],
)
def test_a_bad_message_is_one_line_naming_the_field(msg: object, error: str) -> None:
    with pytest.raises(DecodeError) as info:
        parse_message(msg)  # type: ignore[arg-type]
    assert str(info.value).startswith(error)
    assert "\n" not in str(info.value)


def test_frames_round_trip_and_numpy_travels_as_lists() -> None:
    head = np.array([1.0, 0, 0, 0])
    frame = encode_frame({"type": "reading", "seq": np.int64(4), "t": np.float32(0.5), "head": head})
    assert decode_frame(frame) == {"type": "reading", "seq": 4, "t": 0.5, "head": [1.0, 0.0, 0.0, 0.0]}
    assert isinstance(parse_message(decode_frame(frame)), Reading)


@pytest.mark.parametrize(
    ("data", "error"),
    [
        (b"\xc1", "frame: not msgpack"),
        (msgpack.packb([1, 2]), "frame: expected a msgpack map, got a list of 2"),
        (msgpack.packb("reading"), "frame: expected a msgpack map, got the string 'reading'"),
        (msgpack.packb({"a": 1}) * 2, "frame: holds more than one msgpack object"),
        (msgpack.packb({"type": "reading", "seq": 1})[:-1], "frame: not msgpack"),
        (msgpack.packb({1: 2}), "frame: not msgpack"),
        (b"", "frame: not msgpack"),
    ],
)
def test_a_frame_that_does_not_decode_is_a_decode_error(data: bytes, error: str) -> None:
    with pytest.raises(DecodeError, match="^" + error):
        decode_frame(data)


def test_seq_must_rise_and_a_refused_one_leaves_the_last() -> None:
    guard = SeqGuard()
    for seq in (-3, 0, 7):
        guard.check(seq)
    with pytest.raises(DecodeError, match=r"^seq: 5 is not above the device's last 7$"):
        guard.check(5)
    with pytest.raises(DecodeError, match="seq: 7 is not above"):
        guard.check(7)
    assert guard.last == 7
    guard.check(8)
    assert guard.last == 8


def test_reading_to_message_is_the_inverse_of_parse() -> None:
    msg = _reading_msg()
    back = reading_to_message(parse_message(decode_frame(encode_frame(msg))))  # type: ignore[arg-type]
    assert back == {**msg, "glove": {"left": [0.5] * 22, "right": [float(i) for i in range(22)]}}
    assert reading_to_message(Reading(seq=1, t=2.0)) == {"type": "reading", "seq": 1, "t": 2.0}


def test_a_reading_built_in_code_is_checked() -> None:
    with pytest.raises(ValidationError, match=r"glove.left: expected shape \[22\], got \[21\]"):
        Reading(seq=0, t=0.0, glove={"left": np.zeros(21)})
    with pytest.raises(ValidationError, match="arm.up: unknown side"):
        Reading(seq=0, t=0.0, arm={"up": np.zeros(7)})  # type: ignore[dict-item]


def test_head_angles_by_hand() -> None:
    s = math.sqrt(0.5)
    assert head_yaw_pitch(np.array([s, 0.0, 0.0, s])) == pytest.approx((math.pi / 2, 0.0))  # a quarter turn left
    yaw, pitch = head_yaw_pitch(np.array([math.cos(0.15), 0.0, math.sin(0.15), 0.0]))  # 0.3 rad about y
    assert (yaw, pitch) == pytest.approx((0.0, 0.3))
    w, x, y, z = head_quaternion(0.0, 0.3)
    forward_z = 2 * (x * z - w * y)  # the z of R @ (1, 0, 0): pitch > 0 looks down
    assert forward_z < 0
    assert head_yaw_pitch(2.0 * np.array([s, 0.0, 0.0, s])) == pytest.approx((math.pi / 2, 0.0))  # not normalized


@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5))
def test_head_quaternion_inverts_head_yaw_pitch(yaw: float, pitch: float) -> None:
    q = head_quaternion(yaw, pitch)
    assert float(np.linalg.norm(q)) == pytest.approx(1.0)
    assert head_yaw_pitch(q) == pytest.approx((yaw, pitch), abs=1e-9)
