"""Operator feedback from the robot's sensors (PROTOCOL.md, "feedback"): vibrotactile intensities, contact flags,
and the overlays (arm joint torques, fingertip wrenches) as the wire's fields.

Per fingertip, from the force part of its wrench (``fx fy fz`` of ``fx fy fz tx ty tz``):

    vibro = clip((|f| - f0) / (f1 - f0), 0, 1) ** gamma        contact = |f| > f0

so a touch at ``f0`` starts the motor, ``f1`` saturates it, and ``gamma < 1`` makes light touches felt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.teleop import Feedback

FINGERTIPS: Final = len(emb.FINGERTIPS)  # 10, left thumb..right pinky
_AXES: Final = len(emb.WRENCH_AXES)  # 6


@dataclass(frozen=True)
class VibroCurve:
    """The fingertip force -> vibrotactile intensity curve.

    Attributes:
        f0_n: the force (N) where contact and vibration start; >= 0.
        f1_n: the force (N) where vibration saturates at 1; above ``f0_n``.
        gamma: the curve's exponent; > 0 (< 1 lifts light touches).
    """

    f0_n: float = 0.5
    f1_n: float = 10.0
    gamma: float = 0.6

    def __post_init__(self) -> None:
        for name in ("f0_n", "f1_n", "gamma"):
            if not math.isfinite(getattr(self, name)):
                raise ValidationError(f"vibro.{name}", f"expected a finite number, got {getattr(self, name)}")
        if self.f0_n < 0:
            raise ValidationError("vibro.f0_n", f"expected 0 N or more, got {self.f0_n}")
        if not self.f0_n < self.f1_n:
            raise ValidationError("vibro.f1_n", f"expected above f0_n ({self.f0_n} N), got {self.f1_n}")
        if not self.gamma > 0:
            raise ValidationError("vibro.gamma", f"expected above 0, got {self.gamma}")

    def forces(self, wrench: np.ndarray) -> np.ndarray:
        """``[10]`` fingertip force norms (N) of the ``[60]`` fingertip wrenches."""
        w = np.asarray(wrench, dtype=np.float64)
        if w.shape != (emb.TACTILE_DIM,):
            raise ValidationError("wrench", f"expected shape [{emb.TACTILE_DIM}], got {list(w.shape)}")
        return np.linalg.norm(w.reshape(FINGERTIPS, _AXES)[:, :3], axis=1)

    def intensities(self, wrench: np.ndarray) -> np.ndarray:
        """``[10]`` float32 vibrotactile intensities in [0, 1] of the ``[60]`` fingertip wrenches."""
        x = np.clip((self.forces(wrench) - self.f0_n) / (self.f1_n - self.f0_n), 0.0, 1.0)
        return (x**self.gamma).astype(np.float32)

    def contacts(self, wrench: np.ndarray) -> np.ndarray:
        """``[10]`` bool: the fingertip's force is above ``f0_n``."""
        return self.forces(wrench) > self.f0_n


@dataclass(frozen=True)
class Overlay:
    """What a device shows or plays of one robot tick.

    Attributes:
        torque: ``[14]`` float32 measured arm joint torques (N·m): the arm overlay.
        wrench: ``[60]`` float32 fingertip wrenches: the tactile overlay.
        contacts: ``[10]`` bool fingertip in contact.
        vibro: ``[10]`` float32 intensities in [0, 1].
    """

    torque: np.ndarray
    wrench: np.ndarray
    contacts: np.ndarray
    vibro: np.ndarray

    def to_message(self) -> dict[str, Any]:
        """The feedback message's ``torque``, ``wrench``, ``contacts`` and ``vibro`` fields, as plain lists."""
        return {
            "torque": self.torque.tolist(),
            "wrench": self.wrench.tolist(),
            "contacts": self.contacts.tolist(),
            "vibro": self.vibro.tolist(),
        }


def overlay(feedback: Feedback, curve: VibroCurve | None = None) -> Overlay:
    """The overlays of one robot feedback, with ``curve`` (default :class:`VibroCurve`) for contacts and vibro."""
    curve = curve or VibroCurve()
    wrench = np.asarray(feedback.tactile, dtype=np.float32)
    return Overlay(
        torque=np.asarray(feedback.force, dtype=np.float32),
        wrench=wrench,
        contacts=curve.contacts(wrench),
        vibro=curve.intensities(wrench),
    )
