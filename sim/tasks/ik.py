"""Damped least-squares IK on a palm site, for either arm: what the scripted experts plan keyframes with.

The chain is the torso's yaw and pitch plus one arm's seven joints (the torso leans in so a hand reaches the
far half of the table). The solve runs on a scratch ``MjData`` copied from the live one, so the sim itself is
only read, never written.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim.simulator import Simulator

TORSO_LEAN: tuple[str, ...] = ("torso_yaw", "torso_pitch")
"""The torso joints every arm chain starts with."""


def chain(side: emb.Side) -> tuple[str, ...]:
    """The joints the IK moves for ``side``'s hand: torso yaw/pitch, then that arm's seven."""
    return (*TORSO_LEAN, *emb.JOINT_NAMES[emb.arm_slice(side)])


def chain_index(side: emb.Side) -> np.ndarray:
    """Indices of :func:`chain` in the embodiment layout ``[63]``."""
    return np.array([emb.joint_index(n) for n in chain(side)])


def palm_site(side: emb.Side) -> str:
    """The site at the palm's centre, on the pad side, of ``side``'s hand."""
    return f"{side}_palm_center"


@dataclass(frozen=True)
class PalmGoal:
    """Where the palm site should be and how the hand should face (world frame).

    Attributes:
        pos: ``[3]`` palm site position, m.
        fingers_forward: the hand frame's x axis (along the fingers).
        palm_normal: the hand frame's z axis (out of the palm).
    """

    pos: np.ndarray
    fingers_forward: tuple[float, float, float] = (1.0, 0.0, 0.0)
    palm_normal: tuple[float, float, float] = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class IKConfig:
    """Solver settings: iterations, damping and the tolerances (m, rad-ish) that stop it early."""

    iters: int = 200
    damping: float = 1e-2
    pos_tol: float = 1e-3
    rot_tol: float = 1e-2


def chain_dofs(model: mujoco.MjModel, joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The qpos and dof addresses of ``joints``."""
    ids = [model.joint(n).id for n in joints]
    return np.array([model.jnt_qposadr[j] for j in ids]), np.array([model.jnt_dofadr[j] for j in ids])


def _pose_error(d: mujoco.MjData, sid: int, goal: PalmGoal) -> np.ndarray:
    """``[6]``: position error, then half the sum of the x- and z-axis misalignments (cross products)."""
    rot = d.site_xmat[sid].reshape(3, 3)
    x_des, z_des = np.array(goal.fingers_forward), np.array(goal.palm_normal)
    return np.concatenate(
        [goal.pos - d.site_xpos[sid], 0.5 * (np.cross(rot[:, 0], x_des) + np.cross(rot[:, 2], z_des))]
    )


def solve_palm(
    sim: Simulator, side: emb.Side, q0: np.ndarray, goal: PalmGoal, cfg: IKConfig | None = None
) -> np.ndarray:
    """Joint angles ``[9]`` of :func:`chain` that put ``side``'s palm site at ``goal``, starting from ``q0``.

    The other joints stay where the sim has them; the angles are clipped to the joint ranges each iteration.
    """
    cfg = cfg or IKConfig()
    m = sim.model
    d = mujoco.MjData(m)
    d.qpos[:] = sim.data.qpos
    joints = chain(side)
    qadr, dadr = chain_dofs(m, joints)
    lo, hi = m.jnt_range[[m.joint(n).id for n in joints]].T
    sid = m.site(palm_site(side)).id
    q = np.array(q0, dtype=float, copy=True)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    weights = np.array([1, 1, 1, 0.5, 0.5, 0.5])
    for _ in range(cfg.iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        err = _pose_error(d, sid, goal)
        if np.linalg.norm(err[:3]) < cfg.pos_tol and np.linalg.norm(err[3:]) < cfg.rot_tol:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        jac = np.vstack([jacp[:, dadr], 0.5 * jacr[:, dadr]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + cfg.damping * np.eye(6), err * weights)
        q = np.clip(q + dq, lo, hi)
    return q


def rotation(v: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation about ``v``'s direction by ``|v|`` rad (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / angle
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rotvec(rot: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, rad) of ``[3, 3]`` ``rot`` (angles below pi)."""
    angle = float(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-9:
        return np.zeros(3)
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return w / (2 * np.sin(angle)) * angle
