"""The one abstract robot interface (STYLE §5): sim and hardware look the same to the loop."""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from services.common import embodiment as emb
from services.common.errors import ValidationError


def _frozen(name: str, value: object, dim: int) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.dtype == np.float32 and value.shape == (dim,):
        arr = value.copy()  # the common case, on the loop thread every tick
    else:
        arr = np.array(value, dtype=np.float32, copy=True).reshape(-1)
    if arr.shape != (dim,):
        raise ValidationError(name, f"expected shape [{dim}], got {list(arr.shape)}")
    arr.flags.writeable = False
    return arr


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
        object.__setattr__(self, "qpos", _frozen("qpos", self.qpos, emb.STATE_DIM))
        object.__setattr__(self, "qvel", _frozen("qvel", self.qvel, emb.STATE_DIM))
        object.__setattr__(self, "force", _frozen("force", self.force, emb.FORCE_DIM))
        object.__setattr__(self, "tactile", _frozen("tactile", self.tactile, emb.TACTILE_DIM))


@dataclass(frozen=True)
class JointLimits:
    """Position limits ``[63]`` (rad) and the per-tick delta limit ``[63]`` (rad per control tick)."""

    lower: np.ndarray
    upper: np.ndarray
    max_delta: np.ndarray = field(default_factory=lambda: np.full(emb.STATE_DIM, 0.05, dtype=np.float32))

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "max_delta"):
            object.__setattr__(self, name, _frozen(name, getattr(self, name), emb.STATE_DIM))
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

    def task_metrics(self) -> dict[str, float]:
        """Named task measurements since the last reset (sim: object lift, in-hand rotation, drop); {} if none."""
        return {}

    @property
    def connected(self) -> bool:
        return getattr(self, "_connected", False)

    def info(self) -> dict[str, object]:
        """Static facts for ``/v1/robot/state`` and logs."""
        return {"backend": self.name, "clock": self.clock.mode, "control_hz": self.clock.control_hz}

    def __enter__(self) -> RobotBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
