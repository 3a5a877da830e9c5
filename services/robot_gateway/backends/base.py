"""The one abstract robot interface (STYLE §5): sim and hardware look the same to the loop."""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from services.common import embodiment as emb
from services.common.arrays import frozen_array
from services.common.errors import ValidationError


@dataclass(frozen=True)
class RobotState:
    """One reading of the robot, embodiment layout.

    Attributes:
        qpos: ``[63]`` joint positions (rad).
        qvel: ``[63]`` joint velocities (rad/s).
        force: ``[14]`` measured arm joint torques (N·m).
        tactile: ``[60]`` fingertip wrenches, left hand first, thumb..pinky, ``[fx fy fz tx ty tz]``.
        time: seconds on the backend's clock (sim time or robot wall time).
    """

    qpos: np.ndarray
    qvel: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    time: float = 0.0

    def __post_init__(self) -> None:
        dims = {"qpos": emb.STATE_DIM, "qvel": emb.STATE_DIM, "force": emb.FORCE_DIM, "tactile": emb.TACTILE_DIM}
        for name, dim in dims.items():  # NaN is allowed: a reading reports what the sensor said
            object.__setattr__(self, name, frozen_array(name, getattr(self, name), (dim,), finite=False, flatten=True))


@dataclass(frozen=True)
class JointLimits:
    """Position limits ``[63]`` (rad) and the per-tick delta limit ``[63]`` (rad per control tick)."""

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray = field(default_factory=lambda: np.full(emb.STATE_DIM, 0.05, dtype=np.float32))

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "max_delta"):
            value = frozen_array(name, getattr(self, name), (emb.STATE_DIM,), finite=False, flatten=True)
            object.__setattr__(self, name, value)
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            raise ValidationError("limits", "position limits must be finite")
        if np.any(self.lower > self.upper):
            raise ValidationError("limits", "lower > upper for some joint")
        if np.any(self.max_delta <= 0):
            raise ValidationError("max_delta", "must be > 0")

    def center(self) -> np.ndarray:
        return ((self.lower + self.upper) / 2).astype(np.float32)


@dataclass(frozen=True)
class ClockSpec:
    """How the loop paces itself against this backend.

    Attributes:
        mode: ``realtime`` (sleep to the wall-clock deadline; overruns counted), ``lockstep``
            (no sleep; inference latency converted to ticks), ``wall`` (hardware: the robot's clock).
        control_hz: ticks per second.
        lockstep_latency_ticks: in lockstep, a fixed chunk latency in ticks; None = measured.
    """

    mode: str = "realtime"
    control_hz: float = emb.CONTROL_HZ
    lockstep_latency_ticks: int | None = None

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz


class RobotBackend(abc.ABC):
    """A robot the loop can command. Not thread-safe: only the loop thread calls it.

    ``send_command`` takes ``[63]`` joint position targets and returns what was actually sent
    (after the backend's own clipping), which is what gets logged.
    """

    name: str = "abstract"
    clock: ClockSpec = ClockSpec()
    deadline_misses: int = 0
    """Commands the robot applied after their deadline, since connect (hardware counts them; a sim never misses)."""
    _connected: bool = False

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection (or build the sim). Idempotent."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Close the connection. Idempotent."""

    @abc.abstractmethod
    def reset(self, seed: int = 0) -> RobotState:
        """Bring the robot to its initial state for an episode (sim: reset the scene)."""

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """Read the current state."""

    @abc.abstractmethod
    def send_command(self, target: np.ndarray) -> np.ndarray:
        """Send ``[63]`` joint position targets for one control tick; return the ``[63]`` sent.

        A sim backend advances its physics by one control period here.
        """

    @abc.abstractmethod
    def limits(self) -> JointLimits:
        """Joint position limits from the model or the robot's configuration."""

    def render(self, cameras: Sequence[str], height: int, width: int) -> Mapping[str, np.ndarray]:
        """Camera frames ``[H, W, 3]`` uint8 by name; backends without cameras return black frames."""
        return {c: np.zeros((height, width, 3), dtype=np.uint8) for c in cameras}

    def render_async(self, cameras: Sequence[str], height: int, width: int) -> Future[Mapping[str, np.ndarray]]:
        """Start rendering the current state; the future holds :meth:`render`'s frames.

        The default renders now and returns a finished future; the sim renders a snapshot on its GL thread
        while the loop goes on.
        """
        fut: Future[Mapping[str, np.ndarray]] = Future()
        try:
            fut.set_result(self.render(cameras, height, width))
        except Exception as exc:
            fut.set_exception(exc)
        return fut

    def privileged_state(self) -> bytes:
        """The simulator's full physics state now, float64 little-endian bytes, for a virtual operator to mirror
        (``b""``: not a sim). Read only while an operator streams."""
        return b""

    def begin_episode(self, task: str) -> None:  # noqa: B027 (a hook: backends without task physics ignore it)
        """Called before :meth:`reset` for an episode of ``task``; a sim backend loads the task's physics."""

    def task_metrics(self) -> dict[str, float]:
        """Named task measurements since the last reset (sim: object lift, in-hand rotation, drop); {} if none."""
        return {}

    @property
    def connected(self) -> bool:
        """Whether :meth:`connect` has succeeded and :meth:`disconnect` has not been called since."""
        return self._connected

    def info(self) -> dict[str, object]:
        """Static facts for ``/v1/robot/state`` and logs."""
        return {"backend": self.name, "clock": self.clock.mode, "control_hz": self.clock.control_hz}

    def __enter__(self) -> RobotBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
