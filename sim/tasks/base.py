"""The physics half of a task (DESIGN §11): its scene, randomized reset, success, progress, metrics and expert.

The metadata half (name, instructions, hands, copilot, step limit, metric names) is
``services.common.tasks.TaskInfo``; a task class names its entry there through ``name``. One task per file in
``sim/tasks/``, registered with :func:`sim.tasks.register_task`.

A task owns a :class:`~sim.simulator.Simulator` on its scene. The rollout calls ``reset(seed)``, then each
control tick asks the expert for a command, steps the sim with it and calls ``update()``; ``success()``,
``progress()`` and ``metrics()`` read what ``update()`` tracked.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from services.common import embodiment as emb
from services.common.tasks import TaskInfo, task_info
from services.common.teleop import Pedals, TeleopTargets
from sim.simulator import SimState, Simulator


@dataclass(frozen=True)
class ExpertCommand:
    """What an expert sends for one control tick: the values the teleop path carries.

    Attributes:
        targets: arm ``[14]``, hand ``[44]`` and body ``[5]`` joint targets (a None group keeps its last target).
        pedals: which hands the expert hands to IMCopilot, with the skill and axis.
    """

    targets: TeleopTargets
    pedals: Pedals = field(default_factory=lambda: Pedals(False, False))


class Expert(abc.ABC):
    """A scripted privileged operator: it reads the sim (never writes it) and commands the robot."""

    @abc.abstractmethod
    def act(self, state: SimState, step: int) -> ExpertCommand:
        """The command for control tick ``step`` given the robot's state."""


class SimTask(abc.ABC):
    """One task in the sim.

    Args:
        sim: a simulator on this task's scene (default: a new one on ``info.scene``).
    """

    name: ClassVar[str]
    """The task's name in ``services.common.tasks.TASKS``."""
    hands: ClassVar[tuple[emb.Side, ...]] = ("right",)
    """The hands the task uses."""
    settle_s: ClassVar[float] = 1.0
    """Seconds a rollout runs on after ``success()`` first holds (the hold after a lift, the rest after a seat)."""
    calls_copilot: ClassVar[bool] = False
    """The expert reaches IMCopilot itself: the task takes ``copilot_target`` (a server's ``HOST:PORT``, or
    ``peel_expert.ROBOT_COPILOT`` for the robot's own copilot behind the pedal)."""

    def __init__(self, sim: Simulator | None = None) -> None:
        self.sim = sim if sim is not None else Simulator(self.info.scene)

    @property
    def info(self) -> TaskInfo:
        return task_info(self.name)

    @abc.abstractmethod
    def reset(self, seed: int) -> SimState:
        """A randomized initial state from ``seed`` (the same seed gives the same scene)."""

    def update(self) -> None:  # noqa: B027 (a hook: most tasks track something, some nothing)
        """Track what the metrics need after one control tick (the default tracks nothing)."""

    @abc.abstractmethod
    def success(self) -> bool:
        """Whether the task is done, by the task's own rule."""

    @abc.abstractmethod
    def progress(self) -> float:
        """Progress in ``[0, 1]`` by the task's marks."""

    @abc.abstractmethod
    def metrics(self) -> dict[str, float]:
        """The named metrics of ``info.metrics`` (what the gateway's backend reports)."""

    @abc.abstractmethod
    def expert(self, seed: int) -> Expert:
        """The scripted expert for the episode reset with ``seed``."""


def joint_targets(previous: np.ndarray, cmd: ExpertCommand) -> np.ndarray:
    """The ``[63]`` joint targets ``cmd`` gives, keeping ``previous`` for the groups it leaves None."""
    out = np.array(previous, dtype=np.float32, copy=True)
    for where, value in ((emb.ARM, cmd.targets.arm), (emb.HAND, cmd.targets.hand), (emb.BODY, cmd.targets.body)):
        if value is not None:
            out[where] = value
    return out
