"""Safety layer: hand-computed clamps and a property test (randomized commands never leave the limits)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.common import embodiment as emb
from services.robot_gateway.backends.null import nominal_limits
from services.robot_gateway.safety import SafetyLayer

LIM = nominal_limits(max_delta=0.05)
LAYER = SafetyLayer(LIM)
N = emb.STATE_DIM
_any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)
_commands = arrays(np.float32, N, elements=_any_float)
_inside = arrays(np.float32, N, elements=st.floats(0.0, 1.0, width=32)).map(
    lambda u: np.clip((LIM.lower + u * (LIM.upper - LIM.lower)).astype(np.float32), LIM.lower, LIM.upper)
)


def test_hand_computed_clamps() -> None:
    last = LIM.center().copy()
    target = last.copy()
    target[0] += 1.0  # far: delta-limited to +0.05
    target[1] -= 0.01  # near: passes
    target[emb.HAND.start] = 99.0  # far past the upper limit: delta first, then within limits
    sent, rep = LAYER.apply(target, last)
    assert sent[0] == np.float32(last[0] + np.float32(0.05))
    assert sent[1] == target[1]
    assert sent[emb.HAND.start] == np.float32(last[emb.HAND.start] + np.float32(0.05))
    assert rep.clipped_delta == 2 and rep.clipped_position == 0 and not rep.held


def test_nan_holds_the_last_command() -> None:
    last = LIM.center().copy()
    target = last + 0.01
    target[5] = np.nan
    sent, rep = LAYER.apply(target, last)
    assert rep.held and np.array_equal(sent, last)


def test_position_limits_win_when_last_command_was_outside() -> None:
    last = LIM.upper + 1.0  # e.g. a first reading past the stops
    sent, _ = LAYER.apply(last, last)
    assert np.array_equal(sent, LIM.upper)


@settings(max_examples=300, deadline=None)
@given(target=_commands, last=_inside)
def test_random_commands_never_leave_the_limits(target: np.ndarray, last: np.ndarray) -> None:
    sent, rep = LAYER.apply(target, last)
    assert sent.dtype == np.float32 and sent.shape == (N,)
    assert np.isfinite(sent).all()
    assert (sent >= LIM.lower).all() and (sent <= LIM.upper).all()
    assert (np.abs(sent.astype(np.float64) - last) <= LIM.max_delta.astype(np.float64) + 1e-6).all()
    if not np.isfinite(target).all():
        assert rep.held and np.array_equal(sent, last)


@settings(max_examples=100, deadline=None)
@given(targets=st.lists(_commands, min_size=1, max_size=20), start=_inside)
def test_sequences_stay_inside(targets: list[np.ndarray], start: np.ndarray) -> None:
    last = start
    for t in targets:
        last, _ = LAYER.apply(t, last)
        assert (last >= LIM.lower).all() and (last <= LIM.upper).all()
