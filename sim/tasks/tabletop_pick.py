"""``tabletop_pick``: the right hand picks an object off the table and lifts it.

Success: an object rose at least ``LIFT_SUCCESS_M`` over its height at reset (the rule the gateway judges from
``max_object_lift_m``). Progress marks, each latched once seen: *reached* (the palm site came within
``REACH_M`` of an object), *grasped* (an object touched the thumb and another finger at once), *lifted* (the
success rule).

The expert is a joint-space keyframe script: the arm reaches above the object with its palm facing down
(IK on the palm site, solved once per keyframe), descends, closes the hand, lifts and holds. It presses the
copilot pedal of its hand from the moment the hand is closed, so at run time IMCopilot's skill keeps the
grasp while the arm moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.tasks import LIFT_SUCCESS_M
from services.common.teleop import Pedals, TeleopTargets
from sim import hand as sim_hand
from sim.objects import get_object
from sim.simulator import SimState, Simulator
from sim.tasks import register_task
from sim.tasks.base import Expert, ExpertCommand, SimTask
from sim.tasks.ik import IKConfig, PalmGoal, chain_index, palm_site, solve_palm

GRASP_OBJECTS = ("cube", "tennis", "apple")
"""The objects the expert picks (the can is too wide for the cupping grasp)."""
OBJECT_WORDS = {"cube": "blue cube", "tennis": "tennis ball", "apple": "apple", "can": "can"}
"""How an instruction names each table object."""
REACH_M = 0.08
"""The *reached* mark: palm site to an object's centre."""

Keyframe = tuple[float, np.ndarray, float]
"""``(time_s, joint targets [63], trigger)``."""


@dataclass(frozen=True)
class PickConfig:
    """Timing (s) and geometry (m) of the scripted pick."""

    reach_s: float = 1.6
    descend_s: float = 1.0
    close_s: float = 0.8
    lift_s: float = 1.4
    hover_m: float = 0.12
    grasp_clearance_m: float = 0.0
    grasp_offset_m: tuple[float, float, float] = (-0.05, 0.0, 0.0)  # palm site relative to the object, world
    lift_m: float = 0.15
    close_scale: float = 2.2  # times the hand's cupping posture
    ik_iters: int = 200
    ik_damping: float = 1e-2
    fingers_forward: tuple[float, float, float] = (1.0, 0.0, 0.0)
    palm_normal: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def goal(self, pos: np.ndarray) -> PalmGoal:
        return PalmGoal(pos, self.fingers_forward, self.palm_normal)

    @property
    def ik(self) -> IKConfig:
        return IKConfig(iters=self.ik_iters, damping=self.ik_damping)


def object_pos(sim: Simulator, name: str) -> np.ndarray:
    """``[3]`` world position of table object ``name``."""
    return sim.data.xpos[sim.model.body(f"obj_{name}").id].copy()


def choose_target(sim: Simulator, side: emb.Side = "right") -> str:
    """The graspable object furthest to ``side`` (the robot's right is −y)."""
    sign = 1.0 if side == "right" else -1.0
    return min(GRASP_OBJECTS, key=lambda o: sign * object_pos(sim, o)[1])


def _grasp_pose(scale: float) -> np.ndarray:
    return np.array([scale * sim_hand.DEFAULT_GRASP[s] for s in emb.HAND_JOINT_SUFFIXES])


def keyframes(sim: Simulator, target: str, cfg: PickConfig, side: emb.Side = "right") -> list[Keyframe]:
    """The pick's keyframes (home, hover, grasp, closed, lifted); linear in joint space between them."""
    home = sim.data.ctrl[: emb.STATE_DIM].copy()
    obj, r = object_pos(sim, target), get_object(target).radius
    index, hand = chain_index(side), emb.hand_slice(side)
    open_hand, closed = home[hand].copy(), _grasp_pose(cfg.close_scale)
    off = np.array(cfg.grasp_offset_m)
    hover = obj + off + np.array([0.0, 0.0, r + cfg.hover_m])
    grasp = obj + off + np.array([0.0, 0.0, r * 0.6 + cfg.grasp_clearance_m])
    lift = grasp + np.array([0.0, 0.0, cfg.lift_m])
    q_hover = solve_palm(sim, side, home[index], cfg.goal(hover), cfg.ik)
    q_grasp = solve_palm(sim, side, q_hover, cfg.goal(grasp), cfg.ik)
    q_lift = solve_palm(sim, side, q_grasp, cfg.goal(lift), cfg.ik)

    def pose(q_chain: np.ndarray, q_hand: np.ndarray) -> np.ndarray:
        q = home.copy()
        q[index], q[hand] = q_chain, q_hand
        return q

    t1 = cfg.reach_s
    t2 = t1 + cfg.descend_s
    t3 = t2 + cfg.close_s
    t4 = t3 + cfg.lift_s
    return [
        (0.0, home, 0.0),
        (t1, pose(q_hover, open_hand), 0.0),
        (t2, pose(q_grasp, open_hand), 0.0),
        (t3, pose(q_grasp, closed), 1.0),
        (t4, pose(q_lift, closed), 1.0),
    ]


def interpolate(keys: list[Keyframe], t: float) -> tuple[np.ndarray, float]:
    """Joint targets linear between keyframes at ``t`` s; the trigger steps to a keyframe's value on reaching it."""
    for (t0, q0, c0), (t1, q1, c1) in zip(keys, keys[1:], strict=False):
        if t < t1:
            a = (t - t0) / max(t1 - t0, 1e-9)
            return (1 - a) * q0 + a * q1, c0
        if t == t1:
            return q1, c1
    return keys[-1][1], keys[-1][2]


class PickExpert(Expert):
    """The scripted pick of one episode, planned from the scene as reset (the sim is read, never written).

    Args:
        sim: the simulator, just reset.
        side: the hand that picks; it also gets the copilot pedal.
        skill, axis: what the pedal engages.
        cfg: timing and geometry.
    """

    def __init__(self, sim: Simulator, side: emb.Side, skill: str, axis: str, cfg: PickConfig | None = None) -> None:
        self.cfg = cfg or PickConfig()
        self.side, self.skill, self.axis = side, skill, axis
        self.target = choose_target(sim, side)
        self.keys = keyframes(sim, self.target, self.cfg, side)

    def plan(self, step: int) -> tuple[np.ndarray, float]:
        """``[63]`` joint targets and the trigger (0 or 1) at control tick ``step``."""
        return interpolate(self.keys, step / emb.CONTROL_HZ)

    def act(self, state: SimState, step: int) -> ExpertCommand:
        q, c = self.plan(step)
        targets = TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY])
        pressed = c > 0.5
        pedals = Pedals(self.side == "left" and pressed, self.side == "right" and pressed, self.skill, self.axis)
        return ExpertCommand(targets, pedals)


@register_task
class TabletopPick(SimTask):
    """Pick any table object with the right hand and lift it.

    Args:
        sim: a simulator on ``tabletop`` (default: a new one).
        cfg: the expert's timing and geometry.
    """

    name = "tabletop_pick"
    hands = ("right",)

    def __init__(self, sim: Simulator | None = None, cfg: PickConfig | None = None) -> None:
        super().__init__(sim)
        self.cfg = cfg or PickConfig()
        m = self.sim.model
        self.side: emb.Side = self.hands[0]
        self._objects = np.array([i for i in range(m.nbody) if m.body(i).name.startswith("obj_")], dtype=int)
        self._site = m.site(palm_site(self.side)).id
        self._fingers = _finger_of_body(m, self.side)
        self._object_set = frozenset(int(i) for i in self._objects)
        self.reset(0)

    def reset(self, seed: int) -> SimState:
        state = self.sim.reset(seed)
        self._z0 = self.sim.data.xpos[self._objects, 2].copy()
        self.max_lift = 0.0
        self.marks = {"reached": False, "grasped": False, "lifted": False}
        return state

    def update(self) -> None:
        d = self.sim.data
        self.max_lift = max(self.max_lift, float((d.xpos[self._objects, 2] - self._z0).max()))
        reach = np.linalg.norm(d.xpos[self._objects] - d.site_xpos[self._site], axis=1).min()
        self.marks["reached"] |= bool(reach <= REACH_M)
        self.marks["grasped"] |= self._pinched()
        self.marks["lifted"] |= self.max_lift >= LIFT_SUCCESS_M

    def _pinched(self) -> bool:
        """Whether some object touches the thumb and another finger of the hand now."""
        d, m = self.sim.data, self.sim.model
        touching: dict[int, set[str]] = {}
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            for obj, other in ((b1, b2), (b2, b1)):
                if obj in self._object_set and other in self._fingers:
                    touching.setdefault(int(obj), set()).add(self._fingers[other])
        return any("thumb" in f and len(f) >= 2 for f in touching.values())

    def success(self) -> bool:
        return self.max_lift >= LIFT_SUCCESS_M

    def progress(self) -> float:
        return sum(self.marks.values()) / len(self.marks)

    def metrics(self) -> dict[str, float]:
        return {"max_object_lift_m": round(self.max_lift, 4)}

    def expert(self, seed: int) -> PickExpert:
        """The scripted pick (deterministic: ``seed`` only chose the scene)."""
        return PickExpert(self.sim, self.side, self.info.skill, self.info.axis, self.cfg)


def _finger_of_body(model: mujoco.MjModel, side: emb.Side) -> dict[int, str]:
    """``{body id: finger}`` for every finger link of ``side``'s hand (``{side}_{finger}_...`` bodies)."""
    out: dict[int, str] = {}
    for i in range(model.nbody):
        for f in emb.FINGERS:
            if model.body(i).name.startswith(f"{side}_{f}_"):
                out[i] = f
    return out
