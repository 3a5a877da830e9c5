"""``apple_peeling``: the peel model on hand-built contacts, PCR, the seeded reset, the keyed peeler holder,
both rotation steps, the expert's first stroke and most of a ring through the copilot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.tasks import task_info
from sim.scenes import peeling as scene
from sim.simulator import Simulator
from sim.tasks.peel_model import BladeContact, PeelConfig, PeelRing, pcr_25
from sim.tasks.peel_rotate import CopilotRotate, LocalRotate

CHECKPOINTS = Path(__file__).resolve().parents[2] / "services" / "copilot_server" / "checkpoints"


def _contact(azimuth: float, force: float, speed: float, z: float = 0.02) -> BladeContact:
    return BladeContact(np.array([0.03 * np.cos(azimuth), 0.03 * np.sin(azimuth), z]), force, speed)


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator("peeling")


def test_a_patch_comes_off_with_force_in_the_window_while_sliding() -> None:
    ring = PeelRing(PeelConfig(patches=8, cut_length=0.004))
    c = _contact(np.deg2rad(10), force=3.0, speed=0.05)  # patch 0; 0.05 m/s × 0.02 s = 1 mm per tick
    assert ring.observe([c], 0.02) == [] and ring.observe([c] * 3, 0.02) == [0]
    assert ring.peeled.tolist() == [True] + [False] * 7


@pytest.mark.parametrize(
    ("force", "speed", "z"),
    [(0.1, 0.05, 0.02), (50.0, 0.05, 0.02), (3.0, 0.0, 0.02), (3.0, 0.05, -0.02)],
    ids=["too_light", "too_hard", "not_sliding", "below_the_band"],
)
def test_no_patch_comes_off_outside_the_window(force: float, speed: float, z: float) -> None:
    ring = PeelRing()
    for _ in range(100):
        ring.observe([_contact(1.0, force, speed, z)], 0.02)
    assert not ring.peeled.any() and ring.pcr() == 0.0


def test_patch_index_follows_azimuth_in_the_apple_frame() -> None:
    ring = PeelRing(PeelConfig(patches=8))
    assert [ring.patch_of(_contact(np.deg2rad(a), 1, 1).pos) for a in (5, 50, 95, 185, 355)] == [0, 1, 2, 4, 7]


def test_pcr_and_pcr_25_by_hand() -> None:
    ring = PeelRing(PeelConfig(patches=8))
    ring.cut[:3] = 1.0  # 3 of 8 off
    assert ring.pcr() == pytest.approx(0.375) and pcr_25(ring.pcr()) == 0.25
    assert [pcr_25(p) for p in (0.0, 0.24, 0.25, 0.5, 0.74, 0.875, 1.0)] == [0, 0, 0.25, 0.5, 0.5, 0.75, 1.0]
    ring.cut[:] = 1.0
    assert ring.complete() and ring.pcr() == 1.0


def test_seeded_reset_is_deterministic_and_holds_the_apple(sim: Simulator) -> None:
    a = sim.reset(3).qpos.copy(), sim.data.qpos.copy()
    b = sim.reset(3).qpos.copy(), sim.data.qpos.copy()
    np.testing.assert_array_equal(a[1], b[1])
    apple = sim.data.xpos[sim.model.body(scene.APPLE).id]
    palm = sim.data.site_xpos[sim.model.site("left_palm_center").id]
    assert 0.02 < apple[2] - palm[2] < 0.06 and np.linalg.norm(apple[:2] - palm[:2]) < 0.04


def test_the_flat_handle_keys_the_peelers_yaw_in_its_holder(sim: Simulator) -> None:
    sim.reset(0)
    body = sim.model.body("peeler").id
    targets = np.array(sim.data.ctrl[: emb.STATE_DIM])
    for sign in (1.0, -1.0):
        sim.data.xfrc_applied[body, 3:] = (0.0, 0.0, sign * 0.05)  # N m about the handle's axis
        sim.step(targets, 250)  # 0.5 s of physics
        x = sim.data.xmat[body].reshape(3, 3)[:, 0]
        assert abs(np.arctan2(x[1], x[0])) < np.deg2rad(20)
    sim.data.xfrc_applied[body] = 0.0


def _apple_yaw(sim: Simulator) -> float:
    x = sim.data.xmat[sim.model.body(scene.APPLE).id].reshape(3, 3)[:, 0]
    return float(np.arctan2(x[1], x[0]))


def _run_phase(sim: Simulator, rotator, step: float) -> None:
    targets = np.array(sim.data.ctrl[: emb.STATE_DIM])
    for t in rotator.phase(sim, step):
        if t.arm is not None:
            targets[emb.LEFT_ARM] = t.arm
        if t.hand is not None:
            targets[emb.LEFT_HAND] = t.hand
        sim.step(targets, 10)


def test_local_rotate_turns_the_apple_by_about_the_step(sim: Simulator) -> None:
    sim.reset(0)
    yaw0, step = _apple_yaw(sim), -np.pi / 4  # clockwise: the way the left arm's range goes from the hold
    assert scene.TURN_RANGE[0] <= step <= scene.TURN_RANGE[1]
    _run_phase(sim, LocalRotate(), step)
    turned = (_apple_yaw(sim) - yaw0 + np.pi) % (2 * np.pi) - np.pi
    assert turned == pytest.approx(step, abs=0.15)


def test_copilot_rotate_streams_and_applies_targets(sim: Simulator) -> None:
    from tests.copilot_server.test_server import LoopbackServer

    server = LoopbackServer(CHECKPOINTS)
    try:
        sim.reset(0)
        info = task_info("apple_peeling")
        rot = CopilotRotate(server.target, info.skill, info.axis, seconds_per_rad=1.0)
        before = sim.data.ctrl[emb.LEFT_HAND].copy()
        _run_phase(sim, rot, 0.5)  # 0.5 s: 25 control ticks, 13 observations at 20 Hz
        rot.close()
        assert rot.commands == 13
        assert not np.allclose(sim.data.ctrl[emb.LEFT_HAND], before)
    finally:
        server.stop()


def test_expert_peels_a_patch_on_seed_2() -> None:
    from sim.tasks import make_task
    from sim.tasks.rollout import run_expert

    task = make_task("apple_peeling")
    result = run_expert(task, seed=2, max_steps=400)  # grasp, lift and the first stroke
    assert result.metrics["patches_peeled"] >= 1


def test_expert_peels_most_of_the_ring_with_the_copilot_turning_the_apple() -> None:
    from sim.tasks.apple_peeling import ApplePeeling
    from sim.tasks.rollout import run_expert
    from tests.copilot_server.test_server import LoopbackServer

    server = LoopbackServer(CHECKPOINTS)
    try:
        result = run_expert(ApplePeeling(copilot_target=server.target), seed=8)
    finally:
        server.stop()
    assert result.metrics["patches_peeled"] >= 6 and result.metrics["rotations"] >= 3


def test_pedal_rotate_leaves_the_hand_to_the_robots_copilot() -> None:
    """A virtual operator's rotation phase holds the arm and sends no hand targets, for as long as the
    loopback rotator would run, and turns one way only."""
    from sim.tasks.apple_peeling import ApplePeeling
    from sim.tasks.peel_expert import ROBOT_COPILOT
    from sim.tasks.peel_rotate import PedalRotate

    rot = PedalRotate(seconds_per_rad=4.0)
    ticks = list(rot.phase(None, 0.5))  # type: ignore[arg-type]
    assert len(ticks) == 100 and all(t.arm is None and t.hand is None for t in ticks)
    assert rot.step_range(3.0) == (0.0, float("inf"))
    task = ApplePeeling(copilot_target=ROBOT_COPILOT)
    task.reset(0)
    assert isinstance(task.expert(0).rotator, PedalRotate)  # type: ignore[attr-defined]
