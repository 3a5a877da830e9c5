"""The motion shared by the scripted right-palm experts (gears, charger): IK palm targets, smooth straight palm
paths, hand shaping.

A subclass sets, in its ``__init__``: ``sim``; ``cfg`` with ``move_speed`` (m/s) and ``sag_gain``; ``_idx`` (the
right chain's joint indices, ``ik.chain_index("right")``), ``_q`` (their targets), ``_hand`` (``[22]`` right-hand
targets), ``_rot`` (the palm's goal frame), ``_bias`` (``[3]`` integrated sag) and ``_goal``; and defines
:meth:`palm`, the palm site's position now.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from typing import Any

import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand

DT = 1.0 / emb.CONTROL_HZ
PATH_M_PER_RAD = 0.05
"""A turn of the palm counts as this much path (m) per radian when a move's duration is planned."""


class PalmScript(Expert):
    """A scripted expert that drives the right palm along planned paths (see the module's attributes)."""

    sim: Any
    cfg: Any
    _idx: np.ndarray
    _q: np.ndarray
    _hand: np.ndarray
    _rot: np.ndarray
    _bias: np.ndarray
    _goal: np.ndarray

    @abc.abstractmethod
    def palm(self) -> np.ndarray:
        """``[3]`` the palm site's position now."""

    def _command(self, goal: np.ndarray, integrate: np.ndarray | bool = True) -> ExpertCommand:
        """Targets that bring the palm site to ``goal``; ``integrate`` masks the axes whose sag is integrated."""
        self._goal = goal.copy()
        self._bias += self.cfg.sag_gain * np.asarray(integrate, dtype=float) * (goal - self.palm())
        palm_goal = ik.PalmGoal(goal + self._bias, tuple(self._rot[:, 0]), tuple(self._rot[:, 2]))
        self._q = ik.solve_palm(self.sim, "right", self._q, palm_goal, ik.IKConfig(iters=12))
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        q[self._idx] = self._q
        q[emb.RIGHT_HAND] = self._hand
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]))

    def _turn_to(self, rot: np.ndarray) -> np.ndarray:
        """The rotation vector (rad, world frame) from the palm's goal frame now to ``rot``."""
        return ik.rotvec(rot @ self._rot.T)

    def _move(
        self, goal: np.ndarray, speed: float | None = None, settle: int = 10, turn: np.ndarray | None = None
    ) -> Iterator[ExpertCommand]:
        """A straight palm path from where it is now to ``goal`` (smoothstep in time), then ``settle`` ticks there.

        ``turn`` (a rotation vector, rad, world frame) turns the palm's goal frame by that much along the way.
        """
        start, rot0 = self.palm(), self._rot.copy()
        turn = np.zeros(3) if turn is None else turn
        dist = max(np.linalg.norm(goal - start), PATH_M_PER_RAD * np.linalg.norm(turn))
        n = max(1, int(dist / ((speed or self.cfg.move_speed) * DT)))
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            s = 3 * a * a - 2 * a**3
            self._rot = ik.rotation(s * turn) @ rot0
            yield self._command(start + s * (goal - start))

    def _shape(self, goal: np.ndarray, hand: np.ndarray, ticks: int = 30) -> Iterator[ExpertCommand]:
        """Move the hand's targets linearly to ``hand`` over ``ticks`` while the palm holds ``goal``."""
        start = self._hand.copy()
        for k in range(1, ticks + 1):
            self._hand = start + k / ticks * (hand - start)
            yield self._command(goal, integrate=False)
