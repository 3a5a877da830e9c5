"""The core's observation history and action integration, checked by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.common.errors import ValidationError
from services.common.types import HandObservation
from services.copilot_server.checkpoint import ObsSpec
from services.copilot_server.engine import CopilotEngine, assemble, force_features, step_features
from tests.copilot_server.conftest import LOWER, UPPER, write_checkpoint


def hand_obs(k: float, skill: str = "rotate", axis: str = "z+", side: str = "right") -> HandObservation:
    """Observation number ``k``: every joint at 0.01·k, targets 0.02·k, tactile k."""
    return HandObservation(
        side=side,
        joint_pos=np.full(22, 0.01 * k),
        prev_target=np.full(22, 0.02 * k),
        tactile=np.full(30, float(k)),
        skill=skill,
        axis=axis,
        step=int(k),
    )


def test_features_by_hand(tmp_path: Path) -> None:
    cfg = write_checkpoint(tmp_path)  # joints range over [-0.4, 1.5]
    f = step_features(cfg, hand_obs(3))
    assert f.shape == (44,)
    np.testing.assert_allclose(f[:22], 2 * (0.03 + 0.4) / 1.9 - 1, rtol=1e-5)  # q̂ over the range
    np.testing.assert_allclose(f[22:], 2 * (0.06 + 0.4) / 1.9 - 1, rtol=1e-5)  # q̂_target
    tactile = np.arange(30, dtype=np.float32)  # finger k: [6k .. 6k+5]; forces are the first three
    forces = force_features(ObsSpec(force_scale=5.0, force_clip=3.0), tactile)
    want = np.clip(np.array([[6 * k, 6 * k + 1, 6 * k + 2] for k in range(5)]) / 5.0, -3, 3).reshape(-1)
    np.testing.assert_allclose(forces, want, rtol=1e-6)
    assert forces[0] == 0.0 and forces[3] == pytest.approx(1.2) and forces[-1] == 3.0


def test_history_order_newest_first_then_forces_then_axis(tmp_path: Path) -> None:
    cfg = write_checkpoint(tmp_path)
    engine = CopilotEngine.from_checkpoints(tmp_path)
    spec = cfg.obs
    stream = engine.open_stream()
    feats = [step_features(cfg, hand_obs(k)) for k in range(5)]
    # A new stream repeats its first step; after that the window slides; the observation lists newest first.
    expected = [
        [feats[0]] * 3,
        [feats[1], feats[0], feats[0]],
        [feats[2], feats[1], feats[0]],
        [feats[3], feats[2], feats[1]],
        [feats[4], feats[3], feats[2]],
    ]
    for k in range(5):
        engine.step(stream, hand_obs(k))
        forces = force_features(spec, hand_obs(k).tactile)
        got = assemble(spec, list(stream.steps), forces, "z+")
        want = np.concatenate([*expected[k], forces, [0.0, 0.0, 1.0]])
        np.testing.assert_array_equal(got, want)
        assert got.shape == (spec.obs_dim,) == (150,)
    np.testing.assert_array_equal(assemble(spec, list(stream.steps), forces, "z-")[-3:], [0.0, 0.0, -1.0])


def test_history_restarts_when_axis_changes(tmp_path: Path) -> None:
    write_checkpoint(tmp_path)
    engine = CopilotEngine.from_checkpoints(tmp_path)
    cfg = engine.skills["rotate"].config
    stream = engine.open_stream()
    for k in range(3):
        engine.step(stream, hand_obs(k))
    engine.step(stream, hand_obs(7, axis="z-"))
    assert all(np.array_equal(s, step_features(cfg, hand_obs(7))) for s in stream.steps)


def test_action_integration_by_hand(tmp_path: Path) -> None:
    delta = np.linspace(-2.0, 2.0, 22)  # the head's constant output; the core clips it to [-1, 1]
    write_checkpoint(tmp_path, const_delta=delta, action_scale=0.1)
    engine = CopilotEngine.from_checkpoints(tmp_path)
    obs = hand_obs(1)
    prev = np.linspace(-0.39, 1.49, 22)
    obs = HandObservation("right", obs.joint_pos, prev, obs.tactile, skill="rotate", axis="z+")
    cmd = engine.act(obs)
    clipped = np.clip(delta, -1, 1)
    np.testing.assert_allclose(cmd.delta, clipped, atol=1e-6)
    # q_t = clip(q_{t-1} + λ·Δθ, lower, upper), with q_{t-1} = prev_target
    want = np.clip(prev + 0.1 * clipped, LOWER, UPPER)
    np.testing.assert_allclose(cmd.target, want, atol=1e-6)
    assert cmd.target[0] == pytest.approx(-0.4)  # -0.39 - 0.1 clipped at the lower limit
    assert cmd.target[-1] == pytest.approx(1.5)  # 1.49 + 0.1 clipped at the upper limit
    assert cmd.skill == "rotate" and cmd.checkpoint_id == "rotate-test0" and cmd.side == "right"


def test_act_equals_first_step_of_a_fresh_stream(ckpt_root: Path) -> None:
    engine = CopilotEngine.from_checkpoints(ckpt_root)
    a = engine.act(hand_obs(2))
    s = engine.step(engine.open_stream(), hand_obs(2))
    np.testing.assert_array_equal(a.target, s.target)
    later = engine.open_stream()
    engine.step(later, hand_obs(5))
    assert not np.array_equal(engine.step(later, hand_obs(2)).target, a.target)


@pytest.mark.parametrize(
    ("skill", "axis", "field"), [("spin", "z+", "skill"), ("rotate", "q+", "axis"), ("rotate", "", "axis")]
)
def test_unknown_skill_or_axis(ckpt_root: Path, skill: str, axis: str, field: str) -> None:
    engine = CopilotEngine.from_checkpoints(ckpt_root)
    with pytest.raises(ValidationError) as err:
        engine.act(hand_obs(1, skill=skill, axis=axis))
    assert err.value.field == field


def test_a_misspelt_skill_gets_the_closest_served_names(ckpt_root: Path) -> None:
    engine = CopilotEngine.from_checkpoints(ckpt_root)
    with pytest.raises(ValidationError, match="did you mean 'rotate'") as err:
        engine.act(hand_obs(1, skill="rotat"))
    assert err.value.field == "skill" and isinstance(err.value, KeyError)


def test_stream_keeps_its_side(ckpt_root: Path) -> None:
    engine = CopilotEngine.from_checkpoints(ckpt_root)
    stream = engine.open_stream()
    engine.step(stream, hand_obs(1, side="left"))
    with pytest.raises(ValidationError, match="left hand"):
        engine.step(stream, hand_obs(2, side="right"))


def test_hold_ignores_the_axis(tmp_path: Path) -> None:
    import dataclasses
    import json

    cfg = write_checkpoint(tmp_path, "hold", ("z+",))
    (tmp_path / "hold" / "config.json").write_text(json.dumps(dataclasses.replace(cfg, axis_agnostic=True).to_json()))
    engine = CopilotEngine.from_checkpoints(tmp_path)
    ref = engine.act(hand_obs(1, skill="hold", axis="z+"))
    for axis in ("z-", "x+", "", "none"):
        np.testing.assert_array_equal(engine.act(hand_obs(1, skill="hold", axis=axis)).target, ref.target)
    with pytest.raises(ValidationError):
        engine.act(hand_obs(1, skill="hold", axis="sideways"))
