"""Each backend's own options: a frozen settings model, read from flags and ``DEXMODE_ROBOT_<BACKEND>_*``.

Precedence, highest first: a flag (a keyword given to :meth:`BackendOptions.load`), the backend's environment
variable (``DEXMODE_ROBOT_MUJOCO_CLOCK``), ``.env``, the default. Light on purpose: the options of the
``mujoco`` backend load without MuJoCo.
"""

from __future__ import annotations

from typing import Any, Literal, Self

import pydantic
from pydantic_settings import SettingsConfigDict

from services.common.settings import Settings


class BackendOptions(Settings):
    """Base of every backend's options; a subclass sets ``model_config``'s ``env_prefix``."""

    @classmethod
    def load(cls, **flags: Any) -> Self:
        """Options from flags (None = not given; names this backend lacks are ignored), env vars and defaults.

        Raises:
            ValidationError: a value that does not parse, named by its env var (one line).
        """
        return super().load(**{k: v for k, v in flags.items() if k in cls.model_fields})

    def kwargs(self) -> dict[str, Any]:
        """The backend constructor's keyword options."""
        return self.model_dump()


class NullOptions(BackendOptions):
    """The ``null`` backend: a perfect position-controlled robot, no physics, no cameras."""

    model_config = SettingsConfigDict(env_prefix="DEXMODE_ROBOT_NULL_")
    clock: Literal["realtime", "lockstep"] = "realtime"
    max_delta: float = pydantic.Field(0.05, gt=0)
    """Per-tick joint delta limit (rad)."""


class MujocoOptions(BackendOptions):
    """The ``mujoco`` backend: the sim robot in a scene."""

    model_config = SettingsConfigDict(env_prefix="DEXMODE_ROBOT_MUJOCO_")
    scene: str = "tabletop"
    clock: Literal["realtime", "lockstep"] = "realtime"
    max_delta: float = pydantic.Field(0.05, gt=0)


class HardwareOptions(BackendOptions):
    """The ``hardware`` backend: a robot driver over a socket (DESIGN §8)."""

    model_config = SettingsConfigDict(env_prefix="DEXMODE_ROBOT_HARDWARE_")
    address: str = ""
    """Driver socket ``unix:/path`` or ``tcp:host:port`` (empty: a private unix socket)."""
    spawn: str | None = None
    """Spawn the reference driver for this robot (``mujoco`` | ``null``) instead of connecting to one."""
    scene: str = "tabletop"
    """Scene of a spawned reference driver."""
    connect_timeout_s: float = 60.0
    request_timeout_s: float = 2.0
    deadline_frac: float = 0.5
