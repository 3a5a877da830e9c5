"""``mujoco``: the simulated robot (``sim.Simulator``) behind the robot interface, with a clock.

Clock modes (``ClockSpec.mode``):
    realtime (default): the loop sleeps to each tick's wall-clock deadline, so sim time follows
        wall time and inference latency costs ticks exactly as it would on the robot.
    lockstep: no sleeping; the loop waits for each chunk and places it ``ceil(latency / dt)``
        ticks after its observation (or a fixed ``lockstep_latency_ticks``), so evaluation is
        faster than real time and, with a fixed latency, deterministic.
One ``send_command`` advances the physics by one control period (``substeps`` physics steps).

:meth:`MujocoBackend.privileged_state` hands the full physics state to a virtual operator, which mirrors it into
its own ``MjData`` of the same scene with :func:`restore_state`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.robot_gateway.backends.base import ClockSpec, JointLimits, RobotBackend, RobotState
from services.robot_gateway.backends.registry import register_backend

if TYPE_CHECKING:
    from sim.simulator import Simulator


STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What the privileged state holds: everything ``mj_step`` reads (time, qpos, qvel, act, warm start, ctrl,
applied forces, mocap poses, equality flags, userdata)."""


def capture_state(model: mujoco.MjModel, data: mujoco.MjData) -> bytes:
    """``data``'s full state (:data:`STATE_SPEC`) as float64 little-endian bytes."""
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC), dtype=np.float64)
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    return state.astype("<f8", copy=False).tobytes()


def restore_state(model: mujoco.MjModel, data: mujoco.MjData, blob: bytes) -> None:
    """Mirror a :func:`capture_state` blob (``Feedback.sim_state``) into ``data`` of the same scene, then
    ``mj_forward`` so positions, contacts and sensors match; ValueError when the sizes differ (another scene)."""
    state = np.frombuffer(blob, dtype="<f8").astype(np.float64)
    size = mujoco.mj_stateSize(model, STATE_SPEC)
    if state.size != size:
        raise ValueError(f"sim state holds {state.size} values, this model's holds {size}: not the same scene")
    mujoco.mj_setState(model, data, state, STATE_SPEC)
    mujoco.mj_forward(model, data)


def model_limits(model: mujoco.MjModel, max_delta: float) -> JointLimits:
    """Position limits ``[63]`` from the actuators' control ranges (what the sim clips to); 0 for absent joints."""
    lower = np.zeros(emb.STATE_DIM, dtype=np.float32)
    upper = np.zeros(emb.STATE_DIM, dtype=np.float32)
    for i, name in enumerate(emb.JOINT_NAMES):
        a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if a >= 0:
            lower[i], upper[i] = model.actuator_ctrlrange[a]
    return JointLimits(lower, upper, np.full(emb.STATE_DIM, max_delta, dtype=np.float32))


@register_backend("mujoco")
class MujocoBackend(RobotBackend):
    """The sim robot.

    Args:
        scene: a registered sim scene (``tabletop``, ``inhand/...``).
        clock: ``realtime`` | ``lockstep``.
        control_hz: control rate; the physics runs ``round(1 / (control_hz * timestep))`` steps per tick.
        max_delta: per-tick delta limit (rad).
        lockstep_latency_ticks: fixed chunk latency in lockstep (None: measured).
    """

    name = "mujoco"

    def __init__(self, scene: str = "tabletop", clock: str = "realtime", control_hz: float = emb.CONTROL_HZ,
                 max_delta: float = 0.05, lockstep_latency_ticks: int | None = None) -> None:  # fmt: skip
        if clock not in ("realtime", "lockstep"):
            raise ValueError(f"mujoco clock must be 'realtime' or 'lockstep', got {clock!r}")
        self.scene, self.max_delta = scene, max_delta
        self.clock = ClockSpec(mode=clock, control_hz=control_hz, lockstep_latency_ticks=lockstep_latency_ticks)
        self._sim: Simulator | None = None
        self.substeps = 0
        self._limits: JointLimits | None = None
        self._objects = np.zeros(0, dtype=int)
        self._z0 = np.zeros(0)
        self._max_lift = 0.0
        self._task: Any = None
        self._connected = False

    def connect(self) -> None:
        if self._connected:
            return
        from sim.simulator import Simulator

        # An EGL context is current to one thread: every GL call (render, close) runs on this one,
        # whichever thread (one per episode) calls render.
        self._gl = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mujoco-gl")
        self._sim = sim = self._gl.submit(Simulator, self.scene).result()
        self.substeps = max(1, round(1.0 / (self.clock.control_hz * sim.timestep)))
        self._limits = model_limits(sim.model, self.max_delta)
        names = [sim.model.body(i).name for i in range(sim.model.nbody)]
        self._objects = np.array([i for i, n in enumerate(names) if n.startswith("obj_")], dtype=int)
        self._z0 = sim.data.xpos[self._objects, 2].copy()
        self._snaps = [mujoco.MjData(sim.model) for _ in range(4)]
        self._snap_busy: list[Future[Mapping[str, np.ndarray]] | None] = [None] * len(self._snaps)
        self._snap_next = 0
        self._connected = True

    @property
    def sim(self) -> Simulator:
        """The simulator (connected backends only)."""
        if self._sim is None:
            raise RuntimeError("mujoco backend not connected")
        return self._sim

    def disconnect(self) -> None:
        if self._sim is not None:
            self._gl.submit(self._sim.close).result()
            self._gl.shutdown()
        self._sim, self._connected = None, False

    def _state(self) -> RobotState:
        s = self.sim.state()
        return RobotState(s.qpos, s.qvel, s.force, s.tactile, s.time)

    def begin_episode(self, task: str) -> None:
        """Load ``task``'s physics (``sim/tasks``: its reset, its metrics) when it has one on this scene."""
        from services.common.tasks import task_info
        from sim.tasks import task_classes

        cls = task_classes().get(task)
        self._task = cls(self.sim) if cls is not None and task_info(task).scene == self.scene else None

    def reset(self, seed: int = 0) -> RobotState:
        if self._task is not None:
            self._task.reset(seed)  # the task's randomized scene (the same seed, the same scene)
        else:
            self.sim.reset(seed)
        self._z0 = self.sim.data.xpos[self._objects, 2].copy()
        self._max_lift = 0.0
        return self._state()

    def read_state(self) -> RobotState:
        return self._state()

    def send_command(self, target: np.ndarray) -> np.ndarray:
        lim = self.limits()
        sent = np.clip(np.asarray(target, dtype=np.float32), lim.lower, lim.upper)
        self.sim.step(sent, self.substeps)
        if self._task is not None:
            self._task.update()  # the task tracks its own metrics (lift included)
        elif self._objects.size:
            lift = float((self.sim.data.xpos[self._objects, 2] - self._z0).max())
            self._max_lift = max(self._max_lift, lift)
        return sent

    def limits(self) -> JointLimits:
        if self._limits is None:
            raise RuntimeError("mujoco backend not connected")
        return self._limits

    def render(self, cameras: Sequence[str], height: int, width: int) -> Mapping[str, np.ndarray]:
        return self._gl.submit(self.sim.render, list(cameras), height, width).result()

    def render_async(self, cameras: Sequence[str], height: int, width: int) -> Future[Mapping[str, np.ndarray]]:
        """Snapshot the state now (``mj_copyData``, ~20 µs) and render it on the GL thread (GIL released there).

        Snapshots rotate through a small ring; when every slot is still being rendered, this waits for the
        oldest, so a slow renderer slows the caller rather than corrupting a frame.
        """
        sim = self.sim
        k = self._snap_next % len(self._snaps)
        self._snap_next += 1
        busy = self._snap_busy[k]
        if busy is not None:
            busy.result()
        snap = self._snaps[k]
        mujoco.mj_copyData(snap, sim.model, sim.data)
        fut: Future[Mapping[str, np.ndarray]] = self._gl.submit(sim.render, list(cameras), height, width, snap)
        self._snap_busy[k] = fut
        return fut

    def privileged_state(self) -> bytes:
        """The physics state now (:func:`capture_state`); :func:`restore_state` mirrors it."""
        return capture_state(self.sim.model, self.sim.data)

    def task_metrics(self) -> dict[str, float]:
        """The episode's task metrics (``sim/tasks``) and its progress; without task physics, the scene's own:
        ``max_object_lift_m`` (tabletop objects over their start height); in-hand: ``rotation_rad``, ``dropped``."""
        if self._task is not None:
            measured = {k: round(float(v), 4) for k, v in self._task.metrics().items()}
            return measured | {"progress": round(float(self._task.progress()), 4)}
        out: dict[str, float] = {}
        if self._objects.size:
            out["max_object_lift_m"] = round(self._max_lift, 4)
        if self.sim.spec.obj is not None:
            out["rotation_rad"] = round(self.sim.rotation("z+"), 4)
            out["dropped"] = float(self.sim.dropped())
        return out

    def info(self) -> dict[str, object]:
        return {**super().info(), "scene": self.scene, "substeps": self.substeps}
