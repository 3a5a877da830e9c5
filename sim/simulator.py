"""The simulator API a robot backend wraps: reset, step, state, render, time (DESIGN §2, §8).

    sim = Simulator("tabletop")
    sim.reset(seed=0)
    sim.step(command, substeps=10)          # command: [63] or [64] (the trigger is ignored)
    s = sim.state()                         # SimState, embodiment layout
    frames = sim.render(["head_left"], 224, 224)

Joints absent from a scene (the in-hand scenes have one hand) read 0 and ignore commands.
MuJoCo's qpos order follows the kinematic tree (torso before arms); ``state()`` reorders into
``emb.JOINT_NAMES``. Actuator ``i`` of the full robot is state index ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim.render import CameraRenderer
from sim.scenes import get_scene, inhand


@dataclass(frozen=True)
class SimState:
    """One reading of the robot in embodiment layout.

    Attributes:
        qpos: ``[63]`` joint positions, rad. qvel: ``[63]`` joint velocities, rad/s.
        force: ``[14]`` measured arm joint torques, N·m: the torque each joint's actuator applies
            (``jointactuatorfrc``), i.e. what a joint-output torque sensor reads minus friction;
            in a static pose it balances gravity.
        tactile: ``[60]`` fingertip wrenches, left first, thumb..pinky, ``[fx fy fz tx ty tz]``
            in the fingertip frame (x along the finger, z out of the pad): the force the
            fingertip receives from the distal link, i.e. the contact load plus the tip's weight.
        time: sim time, s.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    time: float


class Simulator:
    """MjModel + MjData of one registered scene, in embodiment layout."""

    def __init__(self, scene: str = "tabletop") -> None:
        self.spec = get_scene(scene)
        self.model = mujoco.MjModel.from_xml_string(self.spec.xml())
        self.data = mujoco.MjData(self.model)
        m = self.model
        jid = [_id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in emb.JOINT_NAMES]
        self.present = np.array([j >= 0 for j in jid])
        self._qadr = np.array([m.jnt_qposadr[j] for j in jid if j >= 0])
        self._dadr = np.array([m.jnt_dofadr[j] for j in jid if j >= 0])
        self._act = np.array([_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in np.array(emb.JOINT_NAMES)[self.present]])
        self._lo, self._hi = m.actuator_ctrlrange[self._act, 0], m.actuator_ctrlrange[self._act, 1]
        self._force = _sensor_index(m, emb.FORCE_NAMES, 1)
        tips = [f"{t}_{k}" for t in emb.FINGERTIPS for k in ("force", "torque")]
        self._tactile = _sensor_index(m, tips, 3)
        self.cameras = tuple(m.camera(i).name for i in range(m.ncam))
        self._renderer = CameraRenderer(m)
        self._tracker: inhand.RotationTracker | None = None
        self.reset(0)

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def reset(self, seed: int = 0) -> SimState:
        """Randomized initial state of the scene from ``seed`` (deterministic)."""
        self.spec.reset(self.model, self.data, np.random.default_rng(seed))
        self.data.time = 0.0
        if self.spec.obj is not None:
            self._tracker = inhand.RotationTracker("z+")
            self._tracker.reset(self.object_quat())
        return self.state()

    def step(self, command: np.ndarray, substeps: int = 1) -> None:
        """Hold ``command`` (``[63]`` or ``[64]`` joint targets, clipped to the ranges) for ``substeps``
        physics steps; the GIL is released while MuJoCo steps."""
        cmd = np.asarray(command, dtype=float)
        if cmd.shape not in ((emb.STATE_DIM,), (emb.ACTION_DIM,)):
            raise ValueError(f"command must have shape (63,) or (64,), got {cmd.shape}")
        self.data.ctrl[self._act] = np.clip(cmd[: emb.STATE_DIM][self.present], self._lo, self._hi)
        mujoco.mj_step(self.model, self.data, substeps)
        if self._tracker is not None:
            self._tracker.update(self.object_quat())

    def state(self) -> SimState:
        d = self.data
        qpos, qvel = np.zeros(emb.STATE_DIM), np.zeros(emb.STATE_DIM)
        qpos[self.present] = d.qpos[self._qadr]
        qvel[self.present] = d.qvel[self._dadr]
        return SimState(qpos, qvel, _gather(d.sensordata, self._force), _gather(d.sensordata, self._tactile), self.time)

    def render(
        self,
        cameras: list[str] | tuple[str, ...],
        height: int = 224,
        width: int = 224,
        data: mujoco.MjData | None = None,
    ) -> dict[str, np.ndarray]:
        """``{camera: [height, width, 3] uint8}`` offscreen; the renderer per size is reused.

        ``data``: render this state instead of the live one (e.g. a snapshot taken with ``mj_copyData``, so
        the physics can step on while a GL thread renders).
        """
        return self._renderer.render(self.data if data is None else data, cameras, height, width)

    # --- in-hand scenes ---------------------------------------------------------------------

    def object_quat(self) -> np.ndarray:
        return self.data.xquat[self.model.body(inhand.OBJECT).id].copy()

    def rotation(self, axis: str = "z+") -> float:
        """Angle (rad) the object turned about ``axis`` since reset (in-hand scenes)."""
        if self._tracker is None:
            raise ValueError(f"scene {self.spec.name!r} has no in-hand object")
        return float(self._tracker.angle * (self._tracker.axis @ inhand.axis_vector(axis)))

    def dropped(self) -> bool:
        """Whether the in-hand object left the hand."""
        if self.spec.obj is None:
            raise ValueError(f"scene {self.spec.name!r} has no in-hand object")
        from sim.objects import get_object

        return bool(inhand.dropped(self.data.xpos[self.model.body(inhand.OBJECT).id], get_object(self.spec.obj).radius))

    def close(self) -> None:
        self._renderer.close()


def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    return int(mujoco.mj_name2id(m, kind, name))


def _sensor_index(m: mujoco.MjModel, names: tuple[str, ...] | list[str], dim: int) -> np.ndarray:
    """sensordata addresses for ``names`` (``dim`` values each); −1 where a sensor is absent."""
    out: list[int] = []
    for n in names:
        s = _id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)
        out.extend(range(m.sensor_adr[s], m.sensor_adr[s] + dim) if s >= 0 else [-1] * dim)
    return np.array(out)


def _gather(data: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.where(index >= 0, data[np.maximum(index, 0)], 0.0)
