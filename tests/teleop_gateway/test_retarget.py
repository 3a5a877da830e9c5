"""Retargeting: readings to targets within the limits (counted), the hand filter, the head, and the exact inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.teleop import Pedals, TeleopTargets
from services.teleop_gateway.calibration import ArmMap, Calibration, GloveMap
from services.teleop_gateway.readings import Reading, head_quaternion
from services.teleop_gateway.retarget import Retargeter

_LEFT_ARM = [(-3.0, 1.0), (-0.4, 2.9), (-2.6, 2.6), (-2.5, 0.05), (-2.8, 2.8), (-1.3, 1.3), (-0.7, 0.7)]
_RIGHT_ARM = [_LEFT_ARM[0], (-2.9, 0.4), *_LEFT_ARM[2:]]  # the right shoulder roll mirrors the left's
_FINGER = [(-0.35, 1.6), (-0.35, 0.35), (0.0, 1.9), (0.0, 1.4)]
_HAND = [(-0.3, 1.2), (-0.2, 1.3), (-0.2, 1.0), (-0.35, 0.35), (-0.2, 1.4), *_FINGER * 3, (0.0, 0.5), *_FINGER]
_BODY = [(-1.4, 1.4), (-0.6, 1.1), (-1.0, 1.0), (-0.3, 0.8), (-0.3, 0.3)]
LOWER, UPPER = np.array(_LEFT_ARM + _RIGHT_ARM + _HAND * 2 + _BODY).T.copy()
NECK_NEUTRAL = (0.0, 0.75)


def retargeter(cal: Calibration | None = None, **kwargs: object) -> Retargeter:
    return Retargeter(cal or Calibration.identity(), LOWER, UPPER, neck_neutral=NECK_NEUTRAL, **kwargs)  # type: ignore[arg-type]


def random_calibration(seed: int, filter_hz: float = 0.0) -> Calibration:
    rng = np.random.default_rng(seed)
    arm = {
        s: ArmMap(rng.uniform(-1e3, 1e3, 7), rng.choice([-1.0, 1.0], 7), rng.uniform(1e-3, 2.0, 7)) for s in emb.SIDES
    }
    lo = {s: rng.uniform(-500, 500, 22) for s in emb.SIDES}
    width = {s: rng.uniform(10, 1000, 22) * rng.choice([-1.0, 1.0], 22) for s in emb.SIDES}  # some read reversed
    glove = {s: GloveMap(lo[s], lo[s] + width[s]) for s in emb.SIDES}
    yaw, pitch = rng.uniform(-math.pi, math.pi), rng.uniform(-0.2, 0.2)
    return Calibration("op", arm, glove, yaw, pitch, filter_hz)


def test_limits_shape_and_dimension() -> None:
    assert LOWER.shape == (emb.STATE_DIM,) and np.all(LOWER < UPPER)
    assert (LOWER[emb.joint_index("right_shoulder_roll")], UPPER[emb.joint_index("neck_pitch")]) == (-2.9, 1.1)


# --- arm ----------------------------------------------------------------------------------------------------------


def test_the_arm_group_waits_for_both_sides_then_keeps_the_last_of_each() -> None:
    rt = retargeter()
    left, right = np.full(7, -0.2), np.full(7, 0.01)
    assert rt.retarget(Reading(0, 0.0, arm={"left": left})).arm is None  # the right arm is unknown
    both = rt.retarget(Reading(1, 0.1, arm={"right": right})).arm
    assert both is not None and both.dtype == np.float32 and both.shape == (14,)
    assert np.allclose(both, np.r_[left, right])
    newer = rt.retarget(Reading(2, 0.2, arm={"left": np.full(7, 0.02)})).arm
    assert np.allclose(newer, np.r_[np.full(7, 0.02), right])  # the right keeps its last target
    assert rt.retarget(Reading(3, 0.3, glove={"left": np.zeros(22)})).arm is None  # no arm in the reading


def test_seeding_from_the_state_fills_only_undriven_sides() -> None:
    rt = retargeter()
    rt.retarget(Reading(0, 0.0, arm={"left": np.full(7, -0.1)}))
    state = np.zeros(emb.STATE_DIM)
    state[emb.RIGHT_ARM] = 0.03
    state[emb.LEFT_ARM] = 0.5  # measured, but the device drives the left arm
    state[emb.HAND] = 5.0  # beyond the hand limits: the seed is clipped
    rt.seed_from_state(state)
    arm = rt.retarget(Reading(1, 0.1, arm={"left": np.full(7, -0.1)})).arm
    assert np.allclose(arm, np.r_[np.full(7, -0.1), np.full(7, 0.03)])
    hand = rt.retarget(Reading(2, 0.2, glove={"right": np.zeros(22)})).hand
    assert np.allclose(hand[:22], UPPER[emb.LEFT_HAND]) and np.allclose(hand[22:], LOWER[emb.RIGHT_HAND])


def test_arm_readings_go_through_the_calibration_and_are_clamped_and_counted() -> None:
    cal = Calibration("op", {s: ArmMap([100.0] * 7, [-1.0] * 7, [0.01] * 7) for s in emb.SIDES},
                      {s: GloveMap.identity() for s in emb.SIDES})  # fmt: skip
    rt = retargeter(cal)
    raw = np.full(7, 110.0)  # q = -1 * 0.01 * 10 = -0.1
    raw[3] = -200.0  # q = 3.0: beyond the elbow's 0.05
    arm = rt.retarget(Reading(0, 0.0, arm={"left": raw, "right": np.full(7, 100.0)})).arm
    assert np.allclose(arm[:7], [-0.1, -0.1, -0.1, 0.05, -0.1, -0.1, -0.1]) and np.allclose(arm[7:], 0.0)
    assert (rt.clamped, rt.last_clamped) == (1, 1)
    assert np.flatnonzero(rt.clamped_per_joint).tolist() == [emb.joint_index("left_elbow")]
    rt.retarget(Reading(1, 0.1, arm={"left": np.full(7, 100.0)}))
    assert (rt.clamped, rt.last_clamped) == (1, 0)


# --- hand ---------------------------------------------------------------------------------------------------------


def test_gloves_map_u_into_the_hand_limits() -> None:
    rt = retargeter()
    u = np.linspace(0.0, 1.0, 22)
    u[0], u[21] = -0.5, 1.5  # clamped at both ends, counted
    hand = rt.retarget(Reading(0, 0.0, glove={"left": u, "right": np.full(22, 0.5)})).hand
    lo, hi = LOWER[emb.LEFT_HAND], UPPER[emb.LEFT_HAND]
    expect = lo + np.clip(u, 0, 1) * (hi - lo)
    assert (
        hand is not None
        and np.allclose(hand[:22], expect)
        and (hand[0], hand[21]) == (np.float32(lo[0]), np.float32(hi[21]))
    )
    assert np.allclose(hand[22:], (LOWER[emb.RIGHT_HAND] + UPPER[emb.RIGHT_HAND]) / 2)
    assert rt.last_clamped == 2 and rt.clamped_per_joint[emb.LEFT_HAND][[0, 21]].tolist() == [1, 1]


def test_the_hand_filter_is_a_first_order_low_pass_on_device_time() -> None:
    cal = Calibration("op", {s: ArmMap.identity() for s in emb.SIDES}, {s: GloveMap.identity() for s in emb.SIDES},
                      filter_hz=2.0)  # fmt: skip
    rt = retargeter(cal)
    span = UPPER[emb.LEFT_HAND] - LOWER[emb.LEFT_HAND]
    gloves = lambda u: {"left": np.full(22, u), "right": np.full(22, u)}  # noqa: E731
    first = rt.retarget(Reading(0, 10.0, glove=gloves(0.0))).hand
    assert np.allclose(first[:22], LOWER[emb.LEFT_HAND])  # the first sample passes
    step = rt.retarget(Reading(1, 10.05, glove=gloves(1.0))).hand
    alpha = 1 - math.exp(-2 * math.pi * 2.0 * 0.05)
    assert np.allclose(step[:22], LOWER[emb.LEFT_HAND] + alpha * span, atol=1e-6)
    same_t = rt.retarget(Reading(2, 10.05, glove=gloves(1.0))).hand
    assert np.allclose(same_t, step)  # no time passed, no change
    back = rt.retarget(Reading(3, 9.0, glove=gloves(1.0))).hand
    assert np.allclose(back[:22], UPPER[emb.LEFT_HAND])  # a clock going back resets the filter


# --- head and body ------------------------------------------------------------------------------------------------


def test_the_neck_follows_the_head_from_its_calibrated_neutral() -> None:
    cal = Calibration("op", {s: ArmMap.identity() for s in emb.SIDES}, {s: GloveMap.identity() for s in emb.SIDES},
                      head_yaw=3.0, head_pitch=0.1)  # fmt: skip
    rt = retargeter(cal, torso=(0.1, 0.2, -0.1))
    body = rt.retarget(Reading(0, 0.0, head=head_quaternion(3.0, 0.1))).body
    assert body is not None and np.allclose(body, [0.0, 0.75, 0.1, 0.2, -0.1])
    turned = rt.retarget(Reading(1, 0.0, head=head_quaternion(-2.983, 0.3))).body  # 0.3 rad left, across ±pi
    assert np.allclose(turned[:2], [0.3, 0.95], atol=1e-3)
    down = rt.retarget(Reading(2, 0.0, head=head_quaternion(3.0, 1.0))).body  # 0.9 rad down: beyond 1.1
    assert np.allclose(down[:2], [0.0, 1.1]) and rt.last_clamped == 1
    assert rt.clamped_per_joint[emb.joint_index("neck_pitch")] == 1
    assert rt.retarget(Reading(3, 0.0, arm={"left": np.zeros(7)})).body is None


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"limits_lower": LOWER[:62]}, r"limits_lower: expected shape \[63\], got \[62\]"),
        ({"limits_upper": np.where(np.arange(63) == 3, -5.0, UPPER)}, "lower limit of left_elbow is above"),
        ({"torso": (0.0, 0.9, 0.0)}, "torso: .* is outside the torso's limits"),
        ({"neck_neutral": (0.0,)}, r"neck_neutral: expected shape \[2\]"),
    ],
)
def test_bad_configuration_is_refused(kwargs: dict, error: str) -> None:
    args = {"limits_lower": LOWER, "limits_upper": UPPER, **kwargs}
    with pytest.raises(ValidationError, match=error):
        Retargeter(Calibration.identity(), **args)


# --- the inverse --------------------------------------------------------------------------------------------------

_targets = st.builds(
    TeleopTargets,
    arm=arrays(np.float32, 14, elements=st.floats(-4, 4, width=32)),
    hand=arrays(np.float32, 44, elements=st.floats(-3, 3, width=32)),
    body=arrays(np.float32, 5, elements=st.floats(-6, 6, width=32)),
)


def _clip(targets: TeleopTargets, rt: Retargeter) -> dict[str, np.ndarray]:
    full = np.r_[targets.arm, targets.hand, targets.body]  # the torso travels as a `torso` reading
    return dict(zip(("arm", "hand", "body"), np.split(np.clip(full, LOWER, UPPER), [14, 58]), strict=True))


@settings(max_examples=200, deadline=None)
@given(_targets, st.integers(0, 2**16))
def test_retarget_inverts_to_reading_up_to_the_clip(targets: TeleopTargets, seed: int) -> None:
    rt = retargeter(random_calibration(seed), torso=(0.1, 0.0, 0.0))
    got = rt.retarget(rt.to_reading(targets, seq=1, t=0.5))
    want = _clip(targets, rt)
    for group in ("arm", "hand", "body"):
        value = getattr(got, group)
        assert value is not None and value.dtype == np.float32
        assert np.allclose(value, want[group], rtol=1e-6, atol=1e-6), group


def test_a_torso_reading_moves_the_torso_and_the_neck_keeps_its_last_target() -> None:
    rt = retargeter(random_calibration(0), torso=(0.1, 0.0, 0.0))
    body = rt.retarget(Reading(seq=1, t=0.0, torso=np.array([0.2, 0.3, -0.1]))).body
    assert body is not None
    want = np.r_[rt.neck_neutral, np.clip([0.2, 0.3, -0.1], LOWER[emb.TORSO], UPPER[emb.TORSO])]
    np.testing.assert_allclose(body, want, atol=1e-6)
    assert rt.retarget(Reading(seq=2, t=0.0, arm={})).body is None  # no head, no torso: the group is not sent


def test_to_reading_says_only_the_groups_set_and_passes_the_pedals() -> None:
    rt = retargeter(random_calibration(0))
    pedals = Pedals(left=True, skill="rotate", axis="z-")
    r = rt.to_reading(TeleopTargets(hand=np.zeros(44, np.float32)), seq=4, t=1.5, pedals=pedals)
    assert (r.seq, r.t, r.pedals, r.arm, r.head) == (4, 1.5, pedals, {}, None) and set(r.glove) == {"left", "right"}


def test_with_the_filter_on_the_hand_converges_to_the_target() -> None:
    rt = retargeter(random_calibration(1, filter_hz=5.0))
    start = rt.to_reading(TeleopTargets(hand=LOWER[emb.HAND].astype(np.float32)), seq=0, t=0.0)
    rt.retarget(start)
    target = (0.3 * LOWER[emb.HAND] + 0.7 * UPPER[emb.HAND]).astype(np.float32)
    errors = []
    for i in range(1, 51):  # 0.5 s at 100 Hz: about 16 time constants of 1 / (2 pi 5 Hz)
        hand = rt.retarget(rt.to_reading(TeleopTargets(hand=target), seq=i, t=0.01 * i)).hand
        errors.append(float(np.abs(hand - target).max()))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False) if a > 1e-6)
    assert errors[0] > 0.1 and errors[-1] < 1e-5
