"""Procedural MJCF of the full 63-DoF robot (DESIGN §2), capsule/box geometry, no meshes.

World frame: x forward, y left, z up. The lower body (pelvis) is fixed; torso yaw/pitch/roll sit
on it, the neck (yaw, pitch) and two 7-DoF arms on the chest, a 22-DoF hand on each wrist.
Actuators and joints are emitted in ``emb.JOINT_NAMES`` order, so actuator ``i`` is state ``i``.

Sign conventions at the zero pose (arms hanging, palms facing the body midline, thumbs forward):
``shoulder_pitch`` < 0 raises the arm forward, ``shoulder_roll`` > 0 abducts the left arm (< 0 the
right), ``elbow`` < 0 bends the forearm forward, ``neck_pitch`` > 0 looks down.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from services.common import embodiment as emb
from sim import hand
from sim.hand import ARM_CONTYPE, WORLD_CONTYPE

ROBOT_TIMESTEP: Final = 1.0 / emb.PHYSICS_HZ  # 2 ms
PELVIS_HEIGHT: Final = 0.86
SHOULDER_Y: Final = 0.20
UPPER_ARM: Final = 0.28
FOREARM: Final = 0.25
WRIST_TO_PALM: Final = 0.045


@dataclass(frozen=True)
class BodyJoint:
    """Axis, range (rad), PD gains, torque limit (N·m) and armature (kg·m²) of an arm/neck/torso joint."""

    axis: tuple[float, float, float]
    lo: float
    hi: float
    kp: float
    kv: float
    tau: float
    armature: float


ARM_JOINTS: Final[dict[str, BodyJoint]] = {
    "shoulder_pitch": BodyJoint((0, 1, 0), -3.0, 1.0, 500.0, 25.0, 150.0, 0.15),
    "shoulder_roll": BodyJoint((1, 0, 0), -0.4, 2.9, 500.0, 25.0, 150.0, 0.15),  # left; mirrored for the right
    "shoulder_yaw": BodyJoint((0, 0, 1), -2.6, 2.6, 300.0, 15.0, 80.0, 0.08),
    "elbow": BodyJoint((0, 1, 0), -2.5, 0.05, 300.0, 15.0, 80.0, 0.08),
    "wrist_yaw": BodyJoint((0, 0, 1), -2.8, 2.8, 60.0, 3.0, 20.0, 0.02),
    "wrist_pitch": BodyJoint((0, 1, 0), -1.3, 1.3, 60.0, 3.0, 20.0, 0.02),
    "wrist_roll": BodyJoint((1, 0, 0), -0.7, 0.7, 60.0, 3.0, 20.0, 0.02),
}
BODY_JOINTS: Final[dict[str, BodyJoint]] = {
    "neck_yaw": BodyJoint((0, 0, 1), -1.4, 1.4, 40.0, 2.0, 10.0, 0.02),
    "neck_pitch": BodyJoint((0, 1, 0), -0.6, 1.1, 40.0, 2.0, 10.0, 0.02),
    "torso_yaw": BodyJoint((0, 0, 1), -1.0, 1.0, 1500.0, 120.0, 300.0, 0.5),
    "torso_pitch": BodyJoint((0, 1, 0), -0.3, 0.8, 1500.0, 120.0, 300.0, 0.5),
    "torso_roll": BodyJoint((1, 0, 0), -0.3, 0.3, 1500.0, 120.0, 300.0, 0.5),
}

HOME: Final[dict[str, float]] = {
    "shoulder_pitch": -0.2,
    "shoulder_roll": 0.12,
    "shoulder_yaw": 0.0,
    "elbow": -1.05,
    "wrist_yaw": -1.57,
    "wrist_pitch": 0.3,
    "wrist_roll": 0.0,
    "neck_pitch": 0.75,
}
"""Home pose (arm values for the left side; roll and yaw are mirrored on the right)."""


def _v(*xs: float) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


def _arm_spec(side: str, suffix: str) -> BodyJoint:
    j = ARM_JOINTS[suffix]
    if side == "right" and suffix == "shoulder_roll":
        return BodyJoint(j.axis, -j.hi, -j.lo, j.kp, j.kv, j.tau, j.armature)
    return j


def joint_spec(name: str) -> BodyJoint | hand.JointSpec:
    """Spec of any of the 63 joints by name."""
    for side in emb.SIDES:
        if name.startswith(side + "_"):
            suffix = name[len(side) + 1 :]
            return _arm_spec(side, suffix) if suffix in ARM_JOINTS else hand.JOINT_SPECS[suffix]
    return BODY_JOINTS[name]


def home_pose() -> list[float]:
    """63 joint targets of the home pose, in state order."""
    q = []
    for name in emb.JOINT_NAMES:
        side = "left" if name.startswith("left_") else "right" if name.startswith("right_") else ""
        suffix = name[len(side) + 1 :] if side else name
        v = HOME.get(suffix, 0.0)
        if side == "right" and suffix in ("shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll"):
            v = -v
        if suffix in hand.JOINT_SPECS:
            v = 0.25 * hand.DEFAULT_GRASP[suffix]  # relaxed, slightly curled fingers
        q.append(v)
    return q


def _jnt(name: str, j: BodyJoint) -> str:
    return (
        f'<joint name="{name}" axis="{_v(*j.axis)}" range="{_v(j.lo, j.hi)}" armature="{_v(j.armature)}" '
        f'damping="{_v(0.1 * j.kv)}"/>'
    )


def _arm(side: str) -> str:
    y = SHOULDER_Y if side == "left" else -SHOULDER_Y
    n = lambda s: f"{side}_{s}"  # noqa: E731
    spec = lambda s: _arm_spec(side, s)  # noqa: E731
    cam_look = (0.97, 0.0, 0.26)  # from the back of the hand along the fingers, tilted 15° toward the palm
    cam = (
        f'<camera name="wrist_{side}" pos="0.0 0 -0.055" xyaxes="0 1 0 {_v(cam_look[2])} 0 {_v(-cam_look[0])}" '
        'fovy="110"/>'
    )
    orient = 'xyaxes="0 0 -1 1 0 0"' if side == "left" else 'xyaxes="0 0 -1 -1 0 0"'
    palm = hand.hand_body(side, pos=f"0 0 {_v(-WRIST_TO_PALM)}", orient=orient, camera=cam)
    return f"""
<body name="{n("upper_arm")}" pos="0 {_v(y)} 0.40">
  {_jnt(n("shoulder_pitch"), spec("shoulder_pitch"))}{_jnt(n("shoulder_roll"), spec("shoulder_roll"))}
  {_jnt(n("shoulder_yaw"), spec("shoulder_yaw"))}
  <geom class="arm" fromto="0 0 0 0 0 {_v(-UPPER_ARM)}" size="0.045" mass="2.2"/>
  <body name="{n("forearm")}" pos="0 0 {_v(-UPPER_ARM)}">
    {_jnt(n("elbow"), spec("elbow"))}{_jnt(n("wrist_yaw"), spec("wrist_yaw"))}
    <geom class="arm" fromto="0 0 0 0 0 {_v(-FOREARM)}" size="0.038" mass="1.3"/>
    <body name="{n("wrist")}" pos="0 0 {_v(-FOREARM)}">
      {_jnt(n("wrist_pitch"), spec("wrist_pitch"))}{_jnt(n("wrist_roll"), spec("wrist_roll"))}
      <geom class="arm" type="sphere" size="0.035" mass="0.4"/>
      {palm}
    </body>
  </body>
</body>"""


def robot_body() -> str:
    """The ``<body name="pelvis">`` subtree (fixed to the world)."""
    torso = "".join(_jnt(j, BODY_JOINTS[j]) for j in emb.TORSO_JOINTS)
    neck = "".join(_jnt(j, BODY_JOINTS[j]) for j in emb.NECK_JOINTS)
    b = emb.STEREO_BASELINE_M / 2
    eye = 'xyaxes="0 -1 0 0 0 1" fovy="70"'
    return f"""
<body name="pelvis" pos="0 0 {_v(PELVIS_HEIGHT)}">
  <geom class="shell" type="box" pos="0 0 -0.05" size="0.12 0.17 0.08" rgba="0.3 0.32 0.36 1"/>
  <geom class="shell" fromto="0 0.09 -0.1 0 0.09 {_v(0.05 - PELVIS_HEIGHT)}" size="0.06" rgba="0.3 0.32 0.36 1"/>
  <geom class="shell" fromto="0 -0.09 -0.1 0 -0.09 {_v(0.05 - PELVIS_HEIGHT)}" size="0.06" rgba="0.3 0.32 0.36 1"/>
  <body name="torso" pos="0 0 0.05">
    {torso}
    <inertial pos="0 0 0.22" mass="18" diaginertia="0.6 0.5 0.25"/>
    <geom class="shell" type="box" pos="0 0 0.22" size="0.11 0.17 0.2"/>
    <geom class="shell" fromto="0 {_v(SHOULDER_Y - 0.02)} 0.40 0 {_v(-SHOULDER_Y + 0.02)} 0.40" size="0.055"/>
    <body name="head" pos="0 0 0.47">
      {neck}
      <inertial pos="0.02 0 0.08" mass="2.5" diaginertia="0.015 0.015 0.012"/>
      <geom class="shell" fromto="0 0 0 0 0 0.06" size="0.035"/>
      <geom class="shell" type="box" pos="0.02 0 0.12" size="0.08 0.09 0.08" rgba="0.85 0.86 0.88 1"/>
      <geom class="shell" type="box" pos="0.1 0 0.12" size="0.005 0.07 0.03" rgba="0.05 0.05 0.08 1"/>
      <camera name="head_left" pos="0.105 {_v(b)} 0.12" {eye}/>
      <camera name="head_right" pos="0.105 {_v(-b)} 0.12" {eye}/>
    </body>
    {_arm("left")}{_arm("right")}
  </body>
</body>"""


def robot_actuators() -> str:
    """Position actuators on all 63 joints, in ``emb.JOINT_NAMES`` order."""
    out = []
    for name in emb.JOINT_NAMES:
        j = joint_spec(name)
        out.append(
            f'<position name="{name}" joint="{name}" kp="{_v(j.kp)}" kv="{_v(j.kv)}" ctrlrange="{_v(j.lo, j.hi)}" '
            f'forcerange="{_v(-j.tau, j.tau)}"/>'
        )
    return "".join(out)


def robot_sensors() -> str:
    """Arm joint torques (14, ``emb.FORCE_NAMES``) then fingertip F/T (left first, thumb..pinky)."""
    torques = "".join(
        f'<jointactuatorfrc name="{n}" joint="{j}"/>' for n, j in zip(emb.FORCE_NAMES, emb.ARM_JOINTS, strict=True)
    )
    return torques + "".join(hand.hand_sensors(s) for s in emb.SIDES)


ROBOT_DEFAULTS: Final = f"""
{hand.HAND_DEFAULTS}
<default class="arm"><geom type="capsule" contype="{ARM_CONTYPE}" conaffinity="{WORLD_CONTYPE}"
  rgba="0.8 0.81 0.83 1"/></default>
<default class="shell"><geom type="capsule" contype="0" conaffinity="0" rgba="0.8 0.81 0.83 1" mass="0"/></default>
"""
"""Links: arms collide with the world and objects, hands too, the torso/head shell with nothing."""
