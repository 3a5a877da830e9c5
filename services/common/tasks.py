"""The task registry's metadata half (DESIGN §11): what every floor may know of a task without MuJoCo.

The physics half (scene, reset, success and progress in the sim, the scripted expert) lives in ``sim/``; the
gateway, collection and evaluation read this one. A new task is its entry here and its ``sim/tasks`` file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from services.common import embodiment as emb
from services.common.names import lookup
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL, SKILL_NAMES

LIFT_SUCCESS_M = 0.05
"""A ``lift`` success: an object rose at least this far."""


@dataclass(frozen=True)
class TaskInfo:
    """One task as the services see it.

    Attributes:
        name: the registry name (``POST /v1/episodes {"task": ...}``).
        scene: the sim scene it runs in (``sim/scenes``); a hardware backend names its own.
        instructions: language prompts an episode of this task may carry (the first is the default).
        copilot_hand: the hand the VLA trigger hands to IMCopilot (``left``/``right``), or None.
        skill, axis: the IMCopilot skill and axis that hand gets.
        success: ``lift`` (an object rose >= 5 cm), ``rotate`` (turned >= 2π, no drop), ``gears`` (all three
            gears seated), ``charger`` (prongs >= 8 mm deep in the strip), ``tube`` (the tube upright in
            its target slot, released), ``peel`` (a full ring peeled: PCR 1), or None (not judged).
        max_steps: the step limit of one episode at the control rate.
        metrics: the task metrics a backend reports for it (names only).
    """

    name: str
    scene: str = "tabletop"
    instructions: tuple[str, ...] = ()
    copilot_hand: str | None = "right"
    skill: str = DEFAULT_SKILL
    axis: str = DEFAULT_AXIS
    success: str | None = None
    max_steps: int = 500
    metrics: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.copilot_hand is not None and self.copilot_hand not in emb.SIDES:
            raise ValueError(f"task {self.name!r}: copilot_hand must be one of {list(emb.SIDES)} or None")
        if self.skill not in SKILL_NAMES:
            raise ValueError(f"task {self.name!r}: unknown skill {self.skill!r}")

    def judge(self, metrics: Mapping[str, float]) -> bool | None:
        """Success from the backend's task metrics; None when the task or the backend cannot tell."""
        if self.success == "lift" and "max_object_lift_m" in metrics:
            return metrics["max_object_lift_m"] >= LIFT_SUCCESS_M
        if self.success == "rotate" and "rotation_rad" in metrics:
            return abs(metrics["rotation_rad"]) >= 2 * math.pi and not metrics.get("dropped", 0.0)
        if self.success == "gears" and "gears_seated" in metrics:
            return metrics["gears_seated"] >= GEARS
        if self.success == "charger" and "insertion_depth_m" in metrics:
            return metrics["insertion_depth_m"] >= CHARGER_INSERTED_M
        if self.success == "tube" and "inserted" in metrics:
            return metrics["inserted"] >= 1.0
        if self.success == "peel" and "pcr" in metrics:
            return metrics["pcr"] >= 1.0
        return None


GEARS = 3
"""Gears of ``gear_assembling``, each to be seated on its own shaft."""

CHARGER_INSERTED_M = 0.008
"""A ``charger`` success: both prongs at least this deep in the strip's slots."""

_LIFT = ("max_object_lift_m",)
_PEEL = ("pcr", "pcr_25", "patches_peeled", "strokes", "rotations")
_TUBE = ("picked", "handed_over", "inserted", "tube_tilt_rad", "tube_slot_offset_m", "tube_seat_height_m")
_CHARGER = ("insertion_depth_m", "max_insertion_depth_m", "grasped", "lifted", "aligned", "inserted")
_GEARS = ("gears_seated", "gear_small_depth_m", "gear_medium_depth_m", "gear_large_depth_m")
_ROTATE = ("rotation_rad", "dropped")

TASKS: Mapping[str, TaskInfo] = MappingProxyType(
    {
        t.name: t
        for t in (
            TaskInfo("tabletop_pick", "tabletop", ("pick up the apple",), "right", "hold", "z+", "lift", 500, _LIFT),
            TaskInfo(
                "tabletop_pick_left",
                "tabletop",
                ("pick up the apple with the left hand",),
                "left",
                "hold",
                "z+",
                "lift",
                500,
                _LIFT,
            ),  # fmt: skip
            TaskInfo("tabletop_rotate", "tabletop", ("rotate the apple",), "right", "rotate", "z+", None, 500),
            TaskInfo(
                "inhand_rotate", "inhand/tennis", ("rotate the ball",), "right", "rotate", "z+", "rotate", 1000, _ROTATE
            ),  # fmt: skip
            TaskInfo(
                "gear_assembling", "gears", ("put each gear on its shaft",), None, "hold", "z+", "gears", 3000, _GEARS
            ),  # fmt: skip
            TaskInfo(
                "charger_plugging",
                "charger",
                ("plug the charger into the power strip",),
                None,
                "hold",
                "z+",
                "charger",
                1500,
                _CHARGER,
            ),  # fmt: skip
            TaskInfo(
                "tube_rearranging",
                "tubes",
                ("move the tube from the rack to the target slot, upright",),
                None,
                "hold",
                "z+",
                "tube",
                1500,
                _TUBE,
            ),  # fmt: skip
            TaskInfo(
                "apple_peeling",
                "peeling",
                ("peel a full ring off the apple",),
                "left",
                "rotate",
                "z+",
                "peel",
                4000,
                _PEEL,
            ),  # fmt: skip
            TaskInfo("idle", "tabletop", (), None, "hold", "z+", None, 500),
        )
    }
)
"""Every task, by name."""

TASK_NAMES: tuple[str, ...] = tuple(TASKS)
PAPER_TASKS: tuple[str, ...] = ("apple_peeling", "tube_rearranging", "gear_assembling", "charger_plugging")
"""The paper's four tasks, in its Table II's column order."""
PAPER_TASK_LABELS: Mapping[str, str] = MappingProxyType(
    dict(zip(PAPER_TASKS, ("Apple Peeling", "Tube Rearr.", "Gear Assem.", "Charger Plug."), strict=True))
)
"""Their column headings in Table II."""
DEMO_TASK = "tabletop_pick"
"""The task ``make demo`` runs."""


def task_info(name: str) -> TaskInfo:
    """Look a task up; a typo gets the closest names (:class:`~services.common.names.UnknownNameError`)."""
    return lookup(TASKS, name, "task")
