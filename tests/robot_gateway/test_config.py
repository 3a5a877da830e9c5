"""Gateway config from env vars and flags; episode validation; the task registry."""

from __future__ import annotations

import pydantic
import pytest

from services.common.errors import ValidationError
from services.common.tasks import task_info
from services.robot_gateway.backends import backend_options
from services.robot_gateway.backends.options import HardwareOptions, MujocoOptions
from services.robot_gateway.config import EpisodeSpec, GatewayConfig


def test_flags_then_env_then_dotenv_then_defaults(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text("DEXMODE_ROBOT_ROBOT_ID=from-dotenv\nDEXMODE_ROBOT_COPILOT_HZ=10\n")
    for k, v in {"DEXMODE_ROBOT_CONTROL_HZ": "25", "DEXMODE_ROBOT_LOG_CAMERAS": "head_left, wrist_right",
                 "DEXMODE_ROBOT_BACKEND": "null", "DEXMODE_ROBOT_LOCKSTEP_LATENCY_TICKS": "4",
                 "DEXMODE_ROBOT_COPILOT_HZ": "30"}.items():  # fmt: skip
        monkeypatch.setenv(k, v)
    cfg = GatewayConfig.load(backend="hardware", robot_id=None)
    assert cfg.control_hz == 25.0 and cfg.log_cameras == ("head_left", "wrist_right")
    assert cfg.backend == "hardware" and cfg.lockstep_latency_ticks == 4
    assert cfg.robot_id == "from-dotenv" and cfg.copilot_hz == 30.0  # the environment wins over .env
    monkeypatch.setenv("DEXMODE_ROBOT_CONTROL_HZ", "fast")
    with pytest.raises(ValidationError, match="DEXMODE_ROBOT_CONTROL_HZ"):
        GatewayConfig.load()
    with pytest.raises(pydantic.ValidationError):
        cfg.control_hz = 1.0  # frozen


def test_each_backend_reads_its_own_options(monkeypatch) -> None:
    monkeypatch.setenv("DEXMODE_ROBOT_MUJOCO_CLOCK", "lockstep")
    monkeypatch.setenv("DEXMODE_ROBOT_HARDWARE_ADDRESS", "tcp:10.0.0.2:7000")
    mj = backend_options("mujoco", scene=None, address="ignored: mujoco has no address")
    assert isinstance(mj, MujocoOptions) and mj.clock == "lockstep" and mj.scene == "tabletop"
    assert backend_options("mujoco", clock="realtime").clock == "realtime"  # a flag wins over the env
    hw = backend_options("hardware", spawn=None)
    assert isinstance(hw, HardwareOptions) and hw.address == "tcp:10.0.0.2:7000" and hw.spawn is None
    monkeypatch.setenv("DEXMODE_ROBOT_NULL_CLOCK", "sometimes")
    with pytest.raises(ValidationError, match="DEXMODE_ROBOT_NULL_CLOCK"):
        backend_options("null")
    with pytest.raises(ValidationError, match="did you mean 'mujoco'"):
        backend_options("mujuco")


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
        task_info("tabletop_pik")


def test_operator_frames_teleop_timing_and_episode_cameras(monkeypatch) -> None:
    cfg = GatewayConfig()
    assert (cfg.teleop_timeout_s, cfg.lockstep_teleop_wait_s) == (0.1, 2.0)  # DESIGN §12: hold after 100 ms
    assert (cfg.feedback_cameras, cfg.feedback_hz, cfg.feedback_image_size) == (("head_left", "head_right"), 25.0, 224)
    monkeypatch.setenv("DEXMODE_ROBOT_FEEDBACK_CAMERAS", "head_left, wrist_left")
    assert GatewayConfig.load().feedback_cameras == ("head_left", "wrist_left")
    monkeypatch.setenv("DEXMODE_ROBOT_FEEDBACK_CAMERAS", "head_middle")
    with pytest.raises(ValidationError, match="DEXMODE_ROBOT_FEEDBACK_CAMERAS"):
        GatewayConfig.load()
    ep = EpisodeSpec("idle", mode="teleop", cameras=["head_left", "wrist_right"], image_hz=50.0)  # type: ignore[arg-type]
    assert ep.cameras == ("head_left", "wrist_right") and ep.to_dict()["image_hz"] == 50.0
    assert EpisodeSpec("idle", mode="teleop").cameras is None  # the gateway's log cameras
    with pytest.raises(ValidationError, match="did you mean 'wrist_left'"):
        EpisodeSpec("idle", mode="teleop", cameras=("wrist_lft",))
    with pytest.raises(ValidationError, match="image_hz"):
        EpisodeSpec("idle", mode="teleop", image_hz=0.0)
