"""``dexmode eval copilot --on-robot``: a skill on the whole robot, through a copilot server's ``Control`` stream.

The stand evaluation (``evaluate.py``) welds one right hand to the world, palm up. Here the hand is on its arm
in the tabletop robot: the arm holds it in the peeling pose (``sim/scenes/peeling.py``'s ``LEFT_ARM_HOLD``, palm
up in front of the chest; mirrored for the right arm), an object is dropped on the palm and grasped
(``inhand.grasp_pose``), and the skill then owns the hand's 22 joints for ``seconds``, reached the way the
robot gateway reaches it: ``HandObservation`` at 20 Hz over a ``Control`` stream of a real copilot server on
loopback (one started here unless ``target`` names one), each answer held until the next. The other hand,
the other arm and the body hold their targets; the physics is the robot's (2 ms steps).

- ``rotate``: the arm holds still. Success = the object turned ≥ 2π about the target axis (world z: the palm
  faces up) within ``seconds`` and was never dropped. Rotation accumulates from the object's orientation at
  every physics step, so it counts past ±π.
- ``hold``: the arm lifts and carries the object: shoulder pitch and yaw and the elbow swing sinusoidally
  (±0.3, ±0.25, ±0.3 rad over 4–5 s periods): the palm sweeps about 30 × 16 × 35 cm, tilting as it goes, at up
  to 0.4 m/s and 3.4 m/s² (0.1 s average). Success = never dropped.
- Dropped = the object's centre more than its radius + 4 cm from the palm site, or 5 cm below it.
- Domain randomization per trial: the stand's (``sim/envs/config.py`` ``DomainRandConfig``: object scale, mass,
  friction and CoM, gravity magnitude and tilt, the hand's PD gains per joint), the drop point ± 3 mm, a random
  yaw; the policy and the baseline get the same draws.

The baseline is the grasp left alone: the hand keeps its closed targets (no copilot). Results use the stand
evaluation's schema (``policy.<object>.{success_rate, drop_rate, rad_per_s, successes, trials}`` and ``overall``,
``baseline`` likewise) plus ``hand``, ``on_robot`` and the options.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.skills import DEFAULT_AXIS, TRAINED_SKILL
from services.common.types import HandObservation

if TYPE_CHECKING:
    from sim.envs.config import DomainRandConfig

HOLD_SECONDS: Final = 20.0
COPILOT_HZ: Final = 20.0
SETTLE_S: Final = 0.5
MIRRORED_ARM_JOINTS: Final = ("shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll")
"""Arm joints whose sign flips from the left arm to the right (``sim/robot.py``'s home pose rule)."""
CARRY: Final = {"shoulder_pitch": (0.3, 4.0), "shoulder_yaw": (0.25, 5.0), "elbow": (0.3, 4.0)}
"""``hold``'s arm motion: joint → (amplitude rad, period s), added to the hold pose."""


@dataclass(frozen=True)
class OnRobotOptions:
    skill: str = TRAINED_SKILL
    hand: str = "left"
    axis: str = DEFAULT_AXIS
    trials: int = 30
    objects: tuple[str, ...] = ("pingpong", "tennis", "apple")
    seed: int = 1000
    seconds: float = HOLD_SECONDS
    baseline: bool = True
    target: str | None = None
    """A running copilot server (``HOST:PORT``); None starts one on a free loopback port."""
    root: Path | None = None
    """Checkpoint root of the started server (None: the shipped checkpoints)."""


def hold_pose(side: str) -> np.ndarray:
    """The 7 arm joints that hold ``side``'s palm up in front of the chest (the peeling pose, mirrored)."""
    from sim.scenes.peeling import LEFT_ARM_HOLD

    q = np.array(LEFT_ARM_HOLD)
    if side == "right":
        for name in MIRRORED_ARM_JOINTS:
            q[emb.ARM_JOINT_SUFFIXES.index(name)] *= -1.0
    return q


def scene_xml(obj: str, scale: float = 1.0, com: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    """The tabletop robot with its free objects replaced by one ``object`` (``obj``'s shape at ``scale``, its
    centre of mass moved by ``com``, m)."""
    from sim.objects import get_object, object_body
    from sim.scenes.tabletop import tabletop_xml

    xml = tabletop_xml()
    cut, end = xml.index('<body name="obj_'), xml.index("</worldbody>")
    body = object_body(get_object(obj), "object", "0.3 0.0 1.0", scale)
    body = body.replace('<inertial pos="0 0 0"', '<inertial pos="{:.6g} {:.6g} {:.6g}"'.format(*com), 1)
    return xml[:cut] + body + xml[end:]


class Trial:
    """One randomized trial: its own robot model (the stand's domain randomization drawn into it), the robot
    posed, the object grasped in ``side``'s palm."""

    def __init__(self, obj: str, side: str, rng: np.random.Generator) -> None:
        from sim import robot
        from sim.envs.config import DomainRandConfig
        from sim.objects import get_object
        from sim.scenes import inhand

        dr = DomainRandConfig()
        spec = get_object(obj)
        scale = float(rng.uniform(*dr.scale))
        c = min(dr.com, spec.com_max)  # compiled in, as the scale: the body's frame must stay its inertial frame
        com = tuple(float(x) for x in rng.uniform(-c, c, size=3))
        model = mujoco.MjModel.from_xml_string(scene_xml(obj, scale, com))  # type: ignore[arg-type]
        self.model, self.side = model, side
        self.data = mujoco.MjData(model)
        self.radius = spec.radius * scale
        self.hand = emb.hand_slice(side)  # type: ignore[arg-type]
        self.arm = emb.arm_slice(side)  # type: ignore[arg-type]
        self.qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in emb.JOINT_NAMES])
        tip = model.sensor(f"{emb.fingertip_name(side, 'thumb')}_force").id  # type: ignore[arg-type]
        self.tactile = slice(int(model.sensor_adr[tip]), int(model.sensor_adr[tip]) + emb.TACTILE_PER_HAND)
        self.palm = model.site(f"{side}_palm_center").id
        self.body = model.body("object").id
        jnt = model.joint("object").id
        self.obj_qpos = slice(int(model.jnt_qposadr[jnt]), int(model.jnt_qposadr[jnt]) + 7)
        self._randomize(dr, rng)

        home = np.array(robot.home_pose())
        home[self.arm] = hold_pose(side)
        home[self.hand] = 0.0
        self.targets = home
        d = self.data
        d.qpos[self.qadr] = home
        d.ctrl[: emb.STATE_DIM] = home
        mujoco.mj_forward(model, d)
        rot, pos = d.site_xmat[self.palm].reshape(3, 3), d.site_xpos[self.palm]
        back = inhand.GRASPS[obj].back
        rest = pos + rot @ np.array([0.094 - back * self.radius - 0.055, 0.0, self.radius + 0.001])
        rest[:2] += rng.uniform(-0.003, 0.003, size=2)
        yaw = rng.uniform(-np.pi, np.pi)
        d.qpos[self.obj_qpos] = [*rest, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(model, d)
        grip = inhand.grasp_pose(obj)
        steps = max(1, round(SETTLE_S / model.opt.timestep))
        for a in np.linspace(0.1, 1.0, 10):  # close over the first half of the settle time
            self.targets[self.hand] = a * grip
            d.ctrl[: emb.STATE_DIM] = self.targets
            mujoco.mj_step(model, d, max(1, steps // 20))
        mujoco.mj_step(model, d, steps // 2)
        self.t0 = d.time

    def _randomize(self, dr: DomainRandConfig, rng: np.random.Generator) -> None:
        """The rest of the stand's draw (``sim/envs/config.py``; scale and CoM are compiled in): object mass and
        friction, gravity's magnitude and tilt, this hand's PD gains per joint."""
        m, body = self.model, self.body
        mass = rng.uniform(*dr.mass)
        m.body_mass[body] *= mass
        m.body_inertia[body] *= mass
        m.geom_friction[np.flatnonzero(m.geom_bodyid == body)] *= rng.uniform(*dr.friction)
        tilt, az = rng.uniform(0.0, dr.gravity_tilt), rng.uniform(-np.pi, np.pi)
        gdir = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        m.opt.gravity[:] = rng.uniform(*dr.gravity) * gdir
        acts = np.arange(self.hand.start, self.hand.stop)  # actuator i drives state joint i
        kp = m.actuator_gainprm[acts, 0] * rng.uniform(*dr.kp, size=len(acts))
        m.actuator_gainprm[acts, 0] = kp
        m.actuator_biasprm[acts, 1] = -kp
        m.actuator_biasprm[acts, 2] *= rng.uniform(*dr.kv, size=len(acts))
        mujoco.mj_setConst(m, self.data)

    def observation(self, skill: str, axis: str, step: int) -> HandObservation:
        d = self.data
        return HandObservation(self.side, d.qpos[self.qadr[self.hand]], self.targets[self.hand].copy(),
                               d.sensordata[self.tactile].copy(), skill, axis, step, d.time)  # fmt: skip

    def dropped(self) -> bool:
        d = self.data
        offset = d.xpos[self.body] - d.site_xpos[self.palm]
        return bool(np.linalg.norm(offset) > self.radius + 0.04 or offset[2] < -0.05)

    def run(self, seconds: float, carry: bool, act: Callable[[HandObservation], np.ndarray] | None,
            skill: str, axis: str) -> tuple[bool, float, float]:  # fmt: skip
        """``(dropped, turned about world z in rad, seconds held)``; ``act`` None keeps the grasp's targets."""
        m, d = self.model, self.data
        per_obs = max(1, round(1.0 / (COPILOT_HZ * m.opt.timestep)))
        hold = hold_pose(self.side)
        arm_idx = {n: self.arm.start + emb.ARM_JOINT_SUFFIXES.index(n) for n in CARRY}
        turned, q0 = 0.0, d.xquat[self.body].copy()
        rel, neg, vel = np.empty(4), np.empty(4), np.empty(3)
        for k in range(round(seconds * COPILOT_HZ)):
            if act is not None:
                self.targets[self.hand] = act(self.observation(skill, axis, k))
            for _ in range(per_obs):
                if carry:
                    t = d.time - self.t0
                    for name, (amp, period) in CARRY.items():
                        j = arm_idx[name]
                        self.targets[j] = hold[j - self.arm.start] + amp * np.sin(2 * np.pi * t / period)
                d.ctrl[: emb.STATE_DIM] = self.targets
                mujoco.mj_step(m, d)
                mujoco.mju_negQuat(neg, q0)
                mujoco.mju_mulQuat(rel, d.xquat[self.body], neg)
                mujoco.mju_quat2Vel(vel, rel, 1.0)
                turned += float(vel[2])
                q0 = d.xquat[self.body].copy()
            if self.dropped():
                return True, turned, d.time - self.t0
        return False, turned, d.time - self.t0


@contextmanager
def copilot_target(opts: OnRobotOptions) -> Iterator[str]:
    """The server to talk to: ``opts.target``, or a copilot server started on a free loopback port."""
    if opts.target:
        yield opts.target
        return
    from services.copilot_server.server import serve_locally

    with serve_locally(opts.root) as target:
        yield target


def _summary(rows: list[tuple[bool, bool, float, float]]) -> dict[str, Any]:
    n = len(rows)
    ok = sum(r[0] for r in rows)
    held = sum(r[3] for r in rows)
    return {
        "success_rate": round(ok / n, 4) if n else 0.0,
        "drop_rate": round(sum(r[1] for r in rows) / n, 4) if n else 0.0,
        "rad_per_s": round(sum(r[2] for r in rows) / held, 4) if held else 0.0,
        "successes": ok,
        "trials": n,
    }


def run_on_robot(opts: OnRobotOptions, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Every object's trials for the policy (through the server) and, if asked, the grasp-alone baseline."""
    from services.common.clients.copilot import CopilotClient
    from services.common.skills import skill_spec

    spec = skill_spec(opts.skill)  # an unknown skill is a one-line error before anything starts
    turns = spec.success == "rotation"  # a turning skill is judged by its rotation; the others by drops
    if opts.hand not in emb.SIDES:
        raise ValueError(f"unknown hand {opts.hand!r}; expected one of {list(emb.SIDES)}")
    sign = emb.ROTATION_AXES.get(opts.axis, (0.0, 0.0, 1.0))[2]
    carry = not turns  # the arm moves while a holding skill holds
    controllers = ("policy", "baseline") if opts.baseline else ("policy",)
    total, done = len(opts.objects) * opts.trials * len(controllers), 0
    rows: dict[str, dict[str, list[tuple[bool, bool, float, float]]]] = {c: {} for c in controllers}
    t_start = time.perf_counter()
    with copilot_target(opts) as target, CopilotClient(target) as client:
        for obj in opts.objects:
            for who in controllers:
                out = rows[who].setdefault(obj, [])
                for k in range(opts.trials):  # the same draws for the policy and the baseline
                    trial = Trial(obj, opts.hand, np.random.default_rng([opts.seed, k]))
                    if who == "policy":
                        with client.control() as stream:
                            act = lambda o, s=stream: np.asarray(s.step(o).target, dtype=float)  # noqa: E731
                            dropped, turned, held = trial.run(opts.seconds, carry, act, opts.skill, opts.axis)
                    else:
                        dropped, turned, held = trial.run(opts.seconds, carry, None, opts.skill, opts.axis)
                    along = sign * turned if turns else 0.0
                    out.append((spec.succeeded(along, dropped), dropped, along, held))
                    done += 1
                    if progress is not None:
                        progress(done, total)
    result: dict[str, Any] = {"on_robot": True, "hand": opts.hand, "skill": opts.skill, "axis": opts.axis}
    result["meta"] = {"skill": opts.skill, "axis": f"{opts.axis} ({opts.hand} hand, on the robot)"}
    for who in controllers:
        result[who] = {obj: _summary(r) for obj, r in rows[who].items()}
        result[who]["overall"] = _summary([x for r in rows[who].values() for x in r])
    result["options"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()}
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    return result
