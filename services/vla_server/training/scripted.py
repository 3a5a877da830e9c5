"""Scripted tabletop demonstrations: a joint-space reach, grasp and lift of a free object.

The right arm reaches above the object with its palm facing down (damped least-squares IK on the
palm site, solved once per keyframe on a scratch ``MjData``), descends, closes the hand, lifts and
holds. The IMCopilot trigger ``c`` is raised from the moment the hand closes, so at run time the
copilot's ``hold`` skill keeps the grasp while the VLA moves the arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import hand as sim_hand
from sim.scenes.tabletop import TABLE_OBJECTS
from sim.simulator import Simulator

PALM_SITE = "right_palm_center"
GRASP_OBJECTS = ("cube", "tennis", "apple")
OBJECT_WORDS = {"cube": "blue cube", "tennis": "tennis ball", "apple": "apple", "can": "can"}


@dataclass(frozen=True)
class ScriptConfig:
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


@dataclass
class Demo:
    """One recorded demonstration, ``T`` ticks at the control rate."""

    instruction: str
    target: str
    state: np.ndarray  # [T, 63]
    force: np.ndarray  # [T, 14]
    tactile: np.ndarray  # [T, 60]
    action: np.ndarray  # [T, 64] commanded targets + trigger
    images: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)  # tick -> camera -> [H, W, 3]
    lifted_m: float = 0.0

    @property
    def success(self) -> bool:
        return self.lifted_m > 0.05


IK_JOINTS = ("torso_yaw", "torso_pitch", *emb.JOINT_NAMES[emb.RIGHT_ARM])
"""The torso leans in so the right arm reaches the far half of the table."""
IK_INDEX = np.array([emb.joint_index(n) for n in IK_JOINTS])


def _arm_dofs(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    names = IK_JOINTS
    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in names])
    dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in names])
    return qadr, dadr


def solve_ik(sim: Simulator, q_arm0: np.ndarray, target: np.ndarray, cfg: ScriptConfig) -> np.ndarray:
    """Torso yaw/pitch + right-arm angles (``IK_JOINTS``): palm site at ``target``, palm down, fingers forward."""
    m = sim.model
    d = mujoco.MjData(m)
    d.qpos[:] = sim.data.qpos
    qadr, dadr = _arm_dofs(m)
    lo, hi = m.jnt_range[[m.joint(n).id for n in IK_JOINTS]].T
    sid = m.site(PALM_SITE).id
    x_des, z_des = np.array(cfg.fingers_forward), np.array(cfg.palm_normal)
    q = q_arm0.copy()
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(cfg.ik_iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        rot = d.site_xmat[sid].reshape(3, 3)
        err = np.concatenate(
            [target - d.site_xpos[sid], 0.5 * (np.cross(rot[:, 0], x_des) + np.cross(rot[:, 2], z_des))]
        )
        if np.linalg.norm(err[:3]) < 1e-3 and np.linalg.norm(err[3:]) < 1e-2:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        jac = np.vstack([jacp[:, dadr], 0.5 * jacr[:, dadr]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + cfg.ik_damping * np.eye(6), err * np.array([1, 1, 1, 0.5, 0.5, 0.5]))
        q = np.clip(q + dq, lo, hi)
    return q


def _grasp_pose(scale: float) -> np.ndarray:
    return np.array([scale * sim_hand.DEFAULT_GRASP[s] for s in emb.HAND_JOINT_SUFFIXES])


def _object_pos(sim: Simulator, name: str) -> np.ndarray:
    return sim.data.xpos[sim.model.body(f"obj_{name}").id].copy()


def choose_target(sim: Simulator) -> str:
    """The graspable object furthest to the robot's right (the right hand's side)."""
    return min(GRASP_OBJECTS, key=lambda o: _object_pos(sim, o)[1])


def keyframes(sim: Simulator, target: str, cfg: ScriptConfig) -> list[tuple[float, np.ndarray, float]]:
    """``(time_s, joint targets [63], trigger)`` keyframes of the pick; linear in joint space between them."""
    from sim.objects import get_object

    home = sim.data.ctrl[: emb.STATE_DIM].copy()
    obj = _object_pos(sim, target)
    r = get_object(target).radius
    open_hand = home[emb.RIGHT_HAND].copy()
    closed = _grasp_pose(cfg.close_scale)
    off = np.array(cfg.grasp_offset_m)
    hover = obj + off + np.array([0.0, 0.0, r + cfg.hover_m])
    grasp = obj + off + np.array([0.0, 0.0, r * 0.6 + cfg.grasp_clearance_m])
    lift = grasp + np.array([0.0, 0.0, cfg.lift_m])
    q_hover = solve_ik(sim, home[IK_INDEX], hover, cfg)
    q_grasp = solve_ik(sim, q_hover, grasp, cfg)
    q_lift = solve_ik(sim, q_grasp, lift, cfg)

    def pose(q_arm: np.ndarray, q_hand: np.ndarray) -> np.ndarray:
        q = home.copy()
        q[IK_INDEX] = q_arm
        q[emb.RIGHT_HAND] = q_hand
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


def _interp(keys: list[tuple[float, np.ndarray, float]], t: float) -> tuple[np.ndarray, float]:
    """Joint targets linear between keyframes; the trigger steps to a keyframe's value on reaching it."""
    for (t0, q0, c0), (t1, q1, c1) in zip(keys, keys[1:], strict=False):
        if t < t1:
            a = (t - t0) / max(t1 - t0, 1e-9)
            return (1 - a) * q0 + a * q1, c0
        if t == t1:
            return q1, c1
    return keys[-1][1], keys[-1][2]


def record_demo(
    seed: int,
    seconds: float = 7.0,
    image_every: int = 5,
    image_size: int = 224,
    cfg: ScriptConfig | None = None,
    sim: Simulator | None = None,
) -> Demo:
    """Run one scripted pick in ``tabletop`` from ``seed`` and record it at the control rate."""
    cfg = cfg or ScriptConfig()
    sim = sim or Simulator("tabletop")
    sim.reset(seed)
    target = choose_target(sim)
    keys = keyframes(sim, target, cfg)
    substeps = emb.PHYSICS_HZ // emb.CONTROL_HZ
    ticks = int(round(seconds * emb.CONTROL_HZ))
    z0 = _object_pos(sim, target)[2]
    states, forces, tactiles, actions, images = [], [], [], [], {}
    for k in range(ticks):
        st = sim.state()
        q, c = _interp(keys, k / emb.CONTROL_HZ)
        a = np.concatenate([q, [c]]).astype(np.float32)
        states.append(st.qpos)
        forces.append(st.force)
        tactiles.append(st.tactile)
        actions.append(a)
        if k % image_every == 0:
            images[k] = sim.render(list(emb.VLA_CAMERAS), image_size, image_size)
        sim.step(a, substeps)
    lifted = float(_object_pos(sim, target)[2] - z0)
    return Demo(
        instruction=f"pick up the {OBJECT_WORDS[target]}",
        target=target,
        state=np.array(states, np.float32),
        force=np.array(forces, np.float32),
        tactile=np.array(tactiles, np.float32),
        action=np.array(actions, np.float32),
        images=images,
        lifted_m=lifted,
    )


__all__ = ["TABLE_OBJECTS", "Demo", "ScriptConfig", "choose_target", "keyframes", "record_demo", "solve_ik"]
