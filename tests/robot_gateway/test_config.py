"""Gateway config from env vars and flags; episode validation; the task registry."""

from __future__ import annotations

import pytest

from services.common.errors import ValidationError
from services.robot_gateway.config import EpisodeSpec, GatewayConfig, task_spec


def test_env_then_overrides() -> None:
    env = {"DEXMODE_ROBOT_CONTROL_HZ": "25", "DEXMODE_ROBOT_LOG_CAMERAS": "head_left, wrist_right",
           "DEXMODE_ROBOT_BACKEND": "null", "DEXMODE_ROBOT_LOCKSTEP_LATENCY_TICKS": "4"}  # fmt: skip
    cfg = GatewayConfig.from_env(env, backend="hardware", scene=None)
    assert cfg.control_hz == 25.0 and cfg.log_cameras == ("head_left", "wrist_right")
    assert cfg.backend == "hardware" and cfg.scene == "tabletop" and cfg.lockstep_latency_ticks == 4
    with pytest.raises(ValidationError, match="DEXMODE_ROBOT_CONTROL_HZ"):
        GatewayConfig.from_env({"DEXMODE_ROBOT_CONTROL_HZ": "fast"})


def test_backend_kwargs_per_backend() -> None:
    assert GatewayConfig(backend="mujoco", clock="lockstep").backend_kwargs()["clock"] == "lockstep"
    hw = GatewayConfig(backend="hardware", driver_address="tcp:10.0.0.2:7000").backend_kwargs()
    assert hw["address"] == "tcp:10.0.0.2:7000" and hw["spawn"] is None


def test_episode_takes_the_task_defaults_and_validates() -> None:
    ep = EpisodeSpec("tabletop_pick_left", "pick")
    assert (ep.copilot_hand, ep.skill, ep.axis) == ("left", "hold", "z+")
    assert EpisodeSpec("tabletop_pick", "pick", copilot_hand="left", skill="rotate").skill == "rotate"
    assert EpisodeSpec("idle", "", mode="teleop").copilot_hand is None  # teleop needs no instruction
    for bad in ({"mode": "fly"}, {"max_steps": 0}, {"seed": -2}, {"copilot_hand": "both"}, {"skill": "juggle"}):
        with pytest.raises(ValidationError):
            EpisodeSpec("tabletop_pick", "pick", **bad)
    with pytest.raises(ValidationError, match="instruction"):
        EpisodeSpec("tabletop_pick", "  ")
    with pytest.raises(ValidationError, match="did you mean"):
        task_spec("tabletop_pik")
