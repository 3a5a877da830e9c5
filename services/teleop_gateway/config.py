"""The teleop gateway's settings: flags, then ``DEXMODE_TELEOP_<FIELD>``, then ``.env``, then defaults."""

from __future__ import annotations

from typing import Annotated

import pydantic
from pydantic_settings import SettingsConfigDict

from services.common.settings import EmptyIsNone, Settings


class TeleopConfig(Settings):
    """How one teleop gateway runs.

    Attributes:
        host: the bind address of both transports.
        port: HTTP port: the device WebSocket ``/v1/devices``, the VR view ``/``, probes, metrics.
        grpc_port: the device gRPC service ``dexmode.v1.TeleopDeviceService`` (0: a free port).
        robot_url: the robot gateway's REST URL (joint limits, episodes).
        robot_grpc: the robot gateway's Teleop gRPC target ``HOST:PORT``.
        robot_token: the robot gateway's bearer token (empty: ``$DEXMODE_ROBOT_TOKEN``, else none).
        token: when set, devices and the view need ``Bearer <token>`` (WebSocket header, gRPC metadata, or the
            view's ``?token=``); the probes stay open.
        calibration_dir: per-operator calibration files (empty: ``$DEXMODE_DATA_DIR/teleop/calibration``).
        neck_neutral: the robot's neck ``yaw, pitch`` (rad) when the operator's head is at its neutral pose.
        torso: the torso's ``yaw, pitch, roll`` targets (rad); the devices do not move it.
        vibro_f0_n / vibro_f1_n / vibro_gamma: the vibrotactile curve: 0 below ``f0``, 1 from ``f1``,
            ``((f - f0) / (f1 - f0)) ** gamma`` between; ``f0`` is also the contact threshold.
        view_hz: the VR view's telemetry rate (frames go as fast as the robot sends them).
        reconnect_s: pause between attempts to reopen the robot link while devices are connected.
    """

    model_config = SettingsConfigDict(env_prefix="DEXMODE_TELEOP_", extra="ignore")

    host: str = "0.0.0.0"
    port: int = 8090
    grpc_port: int = 50081
    robot_url: str = "http://127.0.0.1:8080"
    robot_grpc: str = "127.0.0.1:50071"
    robot_token: Annotated[str | None, EmptyIsNone] = pydantic.Field(default=None, repr=False)
    token: Annotated[str | None, EmptyIsNone] = pydantic.Field(default=None, repr=False)
    calibration_dir: str = ""
    neck_neutral: tuple[float, float] = (0.0, 0.75)
    torso: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vibro_f0_n: float = pydantic.Field(0.5, ge=0)
    vibro_f1_n: float = pydantic.Field(10.0, gt=0)
    vibro_gamma: float = pydantic.Field(0.6, gt=0)
    view_hz: float = pydantic.Field(25.0, gt=0, le=200)
    reconnect_s: float = pydantic.Field(0.5, gt=0)
