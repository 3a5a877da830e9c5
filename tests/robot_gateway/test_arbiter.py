"""Hand-source decisions per mode: VLA, copilot on trigger/pedal, teleop, hold."""

from __future__ import annotations

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from services.robot_gateway import arbiter

HOLD = np.zeros(emb.STATE_DIM, dtype=np.float32)
VLA = np.full(emb.ACTION_DIM, 0.3, dtype=np.float32)
TELE = TeleopTargets(
    arm=np.full(14, 0.1, np.float32), hand=np.full(44, 0.2, np.float32), body=np.full(5, 0.4, np.float32)
)
COP = np.full(emb.HAND_DOF, 0.7, dtype=np.float32)


@pytest.mark.parametrize(
    ("mode", "vla", "teleop", "copilot", "want_hands", "want_arm"),
    [
        ("autonomous", VLA, None, {}, ("vla", "vla"), "vla"),
        ("autonomous", None, None, {}, ("hold", "hold"), "hold"),
        ("autonomous", VLA, None, {"right": COP}, ("vla", "copilot"), "vla"),
        ("autonomous", VLA, None, {"right": None}, ("vla", "hold"), "vla"),  # copilot down: that hand holds
        ("teleop", None, TELE, {}, ("teleop", "teleop"), "teleop"),
        ("teleop", None, None, {}, ("hold", "hold"), "hold"),  # operator silent
        ("teleop", None, TELE, {"left": COP}, ("copilot", "teleop"), "teleop"),
        ("shared", VLA, TELE, {}, ("teleop", "teleop"), "vla"),
        ("shared", None, TELE, {}, ("teleop", "teleop"), "hold"),
    ],
)
def test_sources(mode, vla, teleop, copilot, want_hands, want_arm) -> None:
    out = arbiter.compose(mode, HOLD, vla, teleop, copilot)
    assert out.hand_sources == want_hands and out.arm_source == want_arm
    for side, src in zip(emb.SIDES, want_hands, strict=True):
        q = out.target[emb.hand_slice(side)]
        expect = {"vla": 0.3, "copilot": 0.7, "teleop": 0.2, "hold": 0.0}[src]
        assert np.allclose(q, expect)
    assert np.allclose(out.target[emb.ARM], {"vla": 0.3, "teleop": 0.1, "hold": 0.0}[want_arm])


def test_trigger_threshold_and_latch() -> None:
    assert arbiter.trigger_on(0.51, False) and not arbiter.trigger_on(0.5, True)
    assert arbiter.trigger_on(None, True) and not arbiter.trigger_on(None, False)  # no chunk: keep the decision
    assert arbiter.engaged_hands("autonomous", True, "left", {}) == {"left"}
    assert arbiter.engaged_hands("autonomous", True, None, {}) == set()
    assert arbiter.engaged_hands("autonomous", False, "left", {"right": True}) == set()  # pedals: teleop only
    assert arbiter.engaged_hands("shared", True, "left", {"right": True}) == {"left", "right"}


def test_task_success_is_judged_from_named_metrics() -> None:
    from services.common.tasks import task_info

    pick, rot, idle = task_info("tabletop_pick"), task_info("inhand_rotate"), task_info("idle")
    assert pick.judge({"max_object_lift_m": 0.06}) is True and pick.judge({"max_object_lift_m": 0.01}) is False
    assert pick.judge({}) is None and idle.judge({"max_object_lift_m": 1.0}) is None
    assert rot.judge({"rotation_rad": -6.5, "dropped": 0.0}) is True
    assert rot.judge({"rotation_rad": 6.5, "dropped": 1.0}) is False and rot.judge({"rotation_rad": 3.0}) is False


def test_trigger_latch_engages_at_once_and_releases_after_n_low_ticks():
    latch = arbiter.TriggerLatch(release_ticks=3)
    seq = [0.2, 0.6, 0.4, 0.45, 0.7, 0.1, None, 0.2, 0.3, 0.9]
    got = [latch.update(c) for c in seq]
    #        low    on    low1  low2  on    low1  keep  low2  low3->off  on
    assert got == [False, True, True, True, True, True, True, True, False, True]
    bare = arbiter.TriggerLatch(1)
    assert [bare.update(c) for c in (0.6, 0.5, None, 0.51)] == [True, False, False, True]
    with pytest.raises(ValueError):
        arbiter.TriggerLatch(0)
