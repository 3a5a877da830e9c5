"""The apple-turning step of ``apple_peeling``, pluggable: scripted in the sim, or IMCopilot through its server.

A :class:`Rotator` yields left-hand (and left-arm) targets for one rotation phase, one per control tick; the
expert presses the left pedal while it runs. :class:`LocalRotate` turns the left palm, apple and all, about
the vertical through the apple by IK on the left arm (torso held); :class:`CopilotRotate` streams the left
hand's observations to a copilot server (``Control``, the rotate skill, axis ``z+``) at the skill's rate and
applies the finger targets it answers, as the gateway's ``CopilotHands`` does.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.types import HandObservation
from sim.simulator import Simulator
from sim.tasks import ik


@dataclass(frozen=True)
class Targets:
    """One tick of a rotation phase: left arm ``[7]`` and left hand ``[22]`` targets (None keeps the last)."""

    arm: np.ndarray | None
    hand: np.ndarray | None


class Rotator(abc.ABC):
    """Turns the apple by one step; ``phase`` yields the targets of each control tick until the step is done.

    Attributes:
        turn_range: the least and most total turn of the apple (rad) the rotator can reach from the episode's
            start.
    """

    turn_range: tuple[float, float] = (-math.inf, math.inf)

    def step_range(self, turned: float) -> tuple[float, float]:
        """The least and most step (rad) a phase can take once the apple has turned ``turned`` from the start."""
        return self.turn_range[0] - turned, self.turn_range[1] - turned

    @abc.abstractmethod
    def phase(self, sim: Simulator, step: float) -> Iterator[Targets]:
        """Targets that turn the apple by ``step`` rad about world z."""

    def close(self) -> None:  # noqa: B027 (a hook: only a stream has something to close)
        """Release what the rotator holds (a stream); the default holds nothing."""


def solve_arm(sim: Simulator, side: emb.Side, q0: np.ndarray, goal: ik.PalmGoal, iters: int = 30,
              scratch: mujoco.MjData | None = None) -> np.ndarray:  # fmt: skip
    """``[7]`` arm joints that put ``side``'s palm site at ``goal``, the torso where the sim has it (DLS IK).

    ``scratch`` is an ``MjData`` of ``sim.model`` the solve may overwrite (a caller that solves every tick
    passes its own to skip the allocation); None makes a fresh one. The sim's own data is only read.
    """
    m = sim.model
    d = scratch if scratch is not None else mujoco.MjData(m)
    d.qpos[:] = sim.data.qpos
    joints = tuple(emb.JOINT_NAMES[emb.arm_slice(side)])
    qadr, dadr = ik.chain_dofs(m, joints)
    lo, hi = m.jnt_range[[m.joint(n).id for n in joints]].T
    sid = m.site(ik.palm_site(side)).id
    q = np.array(q0, dtype=float, copy=True)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    weights = np.array([1, 1, 1, 0.5, 0.5, 0.5])
    for _ in range(iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        err = ik._pose_error(d, sid, goal)
        if np.linalg.norm(err[:3]) < 5e-4 and np.linalg.norm(err[3:]) < 5e-3:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        jac = np.vstack([jacp[:, dadr], 0.5 * jacr[:, dadr]])
        q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-2 * np.eye(6), err * weights), lo, hi)
    return q


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class LocalRotate(Rotator):
    """The left palm turned about the vertical through the apple, by IK on the left arm (scripted, sim only).

    Args:
        ticks: control ticks one step takes.
        turn_range: how far the left arm can turn the palm from where the episode starts it, rad.
    """

    def __init__(self, ticks: int = 40, turn_range: tuple[float, float] = (-math.inf, math.inf)) -> None:
        self.ticks, self.turn_range = ticks, turn_range
        self._scratch: mujoco.MjData | None = None

    def phase(self, sim: Simulator, step: float) -> Iterator[Targets]:
        m, d = sim.model, sim.data
        if self._scratch is None or self._scratch.model is not m:
            self._scratch = mujoco.MjData(m)
        site = m.site("left_palm_center").id
        pos0, rot0 = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
        pivot = d.xpos[m.body("apple").id].copy()
        q = d.ctrl[emb.LEFT_ARM].copy()
        for k in range(1, self.ticks + 1):
            s = k / self.ticks
            turn = _rot_z((3 * s * s - 2 * s**3) * step)
            rot = turn @ rot0
            goal = ik.PalmGoal(pivot + turn @ (pos0 - pivot), tuple(rot[:, 0]), tuple(rot[:, 2]))
            q = solve_arm(sim, "left", q, goal, scratch=self._scratch)
            yield Targets(q.copy(), None)
        for _ in range(10):
            yield Targets(q.copy(), None)


class CopilotRotate(Rotator):
    """IMCopilot's rotate skill on the left hand, through a copilot server's ``Control`` stream.

    Each phase opens a fresh stream (fresh history), sends the left hand's joint positions, last targets
    and fingertip wrenches at the skill's rate, holds each answer between observations, and closes the
    stream after ``seconds`` (the server's rate is ``hz``; the control rate is ``emb.CONTROL_HZ``). The skill
    turns the object one way only (counter-clockwise about ``z+``), without end: every step is positive.

    Args:
        target: ``HOST:PORT`` of the copilot server.
        skill, axis: the copilot skill and axis the left hand gets (the task's, ``TaskInfo.skill``/``axis``).
        seconds_per_rad: how long a phase runs per rad of ``step`` (the skill has no notion of a step).
        hz: the skill's observation rate.
    """

    def __init__(self, target: str, skill: str, axis: str, seconds_per_rad: float = 4.0, hz: float = 20.0) -> None:
        from services.common.clients.copilot import CopilotClient

        self.client = CopilotClient(target)
        self.skill, self.axis = skill, axis
        self.seconds_per_rad, self.hz = seconds_per_rad, hz
        self.commands = 0
        """Copilot answers applied so far (over every phase)."""

    def step_range(self, turned: float) -> tuple[float, float]:
        return 0.0, math.inf

    def phase(self, sim: Simulator, step: float) -> Iterator[Targets]:
        every = max(1, round(emb.CONTROL_HZ / self.hz))
        ticks = max(1, round(abs(step) * self.seconds_per_rad * emb.CONTROL_HZ))
        hand: np.ndarray | None = None
        with self.client.control() as stream:
            for k in range(ticks):
                if k % every == 0:
                    st = sim.state()
                    last = sim.data.ctrl[emb.LEFT_HAND].copy()
                    obs = HandObservation("left", st.qpos[emb.LEFT_HAND], last, st.tactile[emb.tactile_slice("left")],
                                          self.skill, self.axis, k // every, st.time)  # fmt: skip
                    hand = np.asarray(stream.step(obs).target, dtype=float)
                    self.commands += 1
                yield Targets(None, hand)

    def close(self) -> None:
        self.client.close()


class PedalRotate(Rotator):
    """IMCopilot through the robot's own copilot: the left pedal is down for the phase (the expert presses it
    around every phase) and the robot gateway's copilot owns the left hand, so the phase only holds the arm
    and sends no hand targets. Used when the expert drives a robot as a (virtual) operator (``dexmode
    collect``); the apple turns as the copilot turns it, read back from the robot.

    Args:
        seconds_per_rad: how long a phase runs per rad of ``step`` (as :class:`CopilotRotate`).
    """

    def __init__(self, seconds_per_rad: float = 4.0) -> None:
        self.seconds_per_rad = seconds_per_rad

    def step_range(self, turned: float) -> tuple[float, float]:
        return 0.0, math.inf  # the skill turns one way, without end (as :class:`CopilotRotate`)

    def phase(self, sim: Simulator, step: float) -> Iterator[Targets]:
        for _ in range(max(1, round(abs(step) * self.seconds_per_rad * emb.CONTROL_HZ))):
            yield Targets(None, None)
