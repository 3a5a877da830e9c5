"""The embodiment contract (DESIGN §2): joint names, order, slices, sensor layouts, cameras, rates.

This is the only module that knows an index. Everything else asks it:

    from services.common import embodiment as emb
    q_left_hand = state[emb.LEFT_HAND]

State vector ``s`` is 63-dim, action vector ``a`` is 64-dim (the state layout plus the
IMCopilot trigger ``c`` at index 63).
"""

from __future__ import annotations

from typing import Final, Literal

from services.common.names import lookup

Side = Literal["left", "right"]
SIDES: Final[tuple[Side, Side]] = ("left", "right")

# --- joints ---------------------------------------------------------------------------------

ARM_JOINT_SUFFIXES: Final = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_yaw",
    "wrist_pitch",
    "wrist_roll",
)
"""Per arm, proximal to distal: shoulder x3, elbow, wrist x3."""

FINGERS: Final = ("thumb", "index", "middle", "ring", "pinky")
"""Fingertip order used by the tactile layout and by the hand joint order."""

FINGER_JOINTS: Final[dict[str, tuple[str, ...]]] = {
    "thumb": ("cmc_fe", "cmc_aa", "mcp_fe", "mcp_aa", "ip"),
    "index": ("mcp_fe", "mcp_aa", "pip", "dip"),
    "middle": ("mcp_fe", "mcp_aa", "pip", "dip"),
    "ring": ("mcp_fe", "mcp_aa", "pip", "dip"),
    "pinky": ("cmc", "mcp_fe", "mcp_aa", "pip", "dip"),
}
"""Per finger joint order (FE = flexion/extension, AA = abduction/adduction)."""

HAND_JOINT_SUFFIXES: Final = tuple(f"{f}_{j}" for f in FINGERS for j in FINGER_JOINTS[f])
"""The 22 joints of one hand, in contract order."""

NECK_JOINTS: Final = ("neck_yaw", "neck_pitch")
TORSO_JOINTS: Final = ("torso_yaw", "torso_pitch", "torso_roll")
BODY_JOINTS: Final = NECK_JOINTS + TORSO_JOINTS

ARM_DOF: Final = len(ARM_JOINT_SUFFIXES)  # 7
HAND_DOF: Final = len(HAND_JOINT_SUFFIXES)  # 22


def arm_joint_names(side: Side) -> tuple[str, ...]:
    """Names of the 7 joints of one arm, e.g. ``left_elbow``."""
    return tuple(f"{side}_{j}" for j in ARM_JOINT_SUFFIXES)


def hand_joint_names(side: Side) -> tuple[str, ...]:
    """Names of the 22 joints of one hand, e.g. ``right_index_pip``."""
    return tuple(f"{side}_{j}" for j in HAND_JOINT_SUFFIXES)


ARM_JOINTS: Final = arm_joint_names("left") + arm_joint_names("right")
HAND_JOINTS: Final = hand_joint_names("left") + hand_joint_names("right")
JOINT_NAMES: Final = ARM_JOINTS + HAND_JOINTS + BODY_JOINTS
"""All 63 actuated joints in state order."""

STATE_DIM: Final = len(JOINT_NAMES)  # 63
TRIGGER_NAME: Final = "copilot_trigger"
ACTION_NAMES: Final = JOINT_NAMES + (TRIGGER_NAME,)
ACTION_DIM: Final = len(ACTION_NAMES)  # 64

# --- slices (valid for both the state and the action vector) ---------------------------------

ARM: Final = slice(0, 2 * ARM_DOF)  # 0-13
LEFT_ARM: Final = slice(0, ARM_DOF)
RIGHT_ARM: Final = slice(ARM_DOF, 2 * ARM_DOF)
HAND: Final = slice(ARM.stop, ARM.stop + 2 * HAND_DOF)  # 14-57
LEFT_HAND: Final = slice(HAND.start, HAND.start + HAND_DOF)
RIGHT_HAND: Final = slice(HAND.start + HAND_DOF, HAND.stop)
BODY: Final = slice(HAND.stop, HAND.stop + len(BODY_JOINTS))  # 58-62
NECK: Final = slice(BODY.start, BODY.start + len(NECK_JOINTS))
TORSO: Final = slice(NECK.stop, BODY.stop)
TRIGGER: Final = STATE_DIM  # 63, action only

GROUPS: Final[dict[str, slice]] = {
    "left_arm": LEFT_ARM,
    "right_arm": RIGHT_ARM,
    "left_hand": LEFT_HAND,
    "right_hand": RIGHT_HAND,
    "neck": NECK,
    "torso": TORSO,
}
"""Joint groups of the state vector, in order; together they cover 0..62 exactly once."""


def arm_slice(side: Side) -> slice:
    return LEFT_ARM if side == "left" else RIGHT_ARM


def hand_slice(side: Side) -> slice:
    return LEFT_HAND if side == "left" else RIGHT_HAND


def joint_index(name: str) -> int:
    """Index of a joint in the state vector.

    Raises:
        UnknownNameError: no joint has that name; the message offers the closest.
    """
    return lookup(_JOINT_INDEX, name, "joint")


_JOINT_INDEX: Final = {n: i for i, n in enumerate(JOINT_NAMES)}

# --- sensors ---------------------------------------------------------------------------------

FORCE_DIM: Final = 2 * ARM_DOF  # 14: measured arm joint torques, arm joint order
FORCE_NAMES: Final = tuple(f"{j}_torque" for j in ARM_JOINTS)

WRENCH_AXES: Final = ("fx", "fy", "fz", "tx", "ty", "tz")
"""6-axis wrench in the fingertip frame; forces in N, torques in N·m."""
TACTILE_PER_HAND: Final = len(FINGERS) * len(WRENCH_AXES)  # 30
TACTILE_DIM: Final = 2 * TACTILE_PER_HAND  # 60
TACTILE_NAMES: Final = tuple(f"{s}_{f}_{a}" for s in SIDES for f in FINGERS for a in WRENCH_AXES)


def tactile_slice(side: Side, finger: str | None = None) -> slice:
    """Slice of the tactile vector for one hand, or for one fingertip of it (6 values)."""
    base = 0 if side == "left" else TACTILE_PER_HAND
    if finger is None:
        return slice(base, base + TACTILE_PER_HAND)
    k = FINGERS.index(finger)
    return slice(base + 6 * k, base + 6 * k + 6)


def fingertip_name(side: Side, finger: str) -> str:
    """Name of a fingertip body/site/sensor prefix, e.g. ``left_thumb_tip``."""
    return f"{side}_{finger}_tip"


FINGERTIPS: Final = tuple(fingertip_name(s, f) for s in SIDES for f in FINGERS)

# --- cameras ---------------------------------------------------------------------------------

CAMERAS: Final = ("head_left", "head_right", "wrist_left", "wrist_right")
VLA_CAMERAS: Final = ("head_left", "wrist_left", "wrist_right")
"""What the VLA sees, in its order; ``base`` is an alias of ``head_left``."""
CAMERA_ALIASES: Final = {"base": "head_left"}
IMAGE_HEIGHT: Final = 224
IMAGE_WIDTH: Final = 224
IMAGE_SHAPE: Final = (IMAGE_HEIGHT, IMAGE_WIDTH, 3)
STEREO_BASELINE_M: Final = 0.06

# --- rates -----------------------------------------------------------------------------------

PHYSICS_HZ: Final = 500
CONTROL_HZ: Final = 50
ACTION_HORIZON: Final = 50  # H: one chunk = 1 s at 50 Hz
DATASET_IMAGE_HZ: Final = 10

# --- in-hand rotation axes (IMCopilot's ``axis`` on the wire) ----------------------------------

ROTATION_AXES: Final[dict[str, tuple[float, float, float]]] = {
    "z+": (0.0, 0.0, 1.0),
    "z-": (0.0, 0.0, -1.0),
    "x+": (1.0, 0.0, 0.0),
    "x-": (-1.0, 0.0, 0.0),
    "y+": (0.0, 1.0, 0.0),
    "y-": (0.0, -1.0, 0.0),
}
"""Axis name -> unit vector; ``z+`` is counter-clockwise about vertical seen from above (the in-hand scenes
hold the hand palm up, so the hand and world frames share z)."""

# --- hand sources (who commands each hand on a tick) -------------------------------------------

HAND_SOURCES: Final = ("vla", "copilot", "teleop", "hold")
HandSource = Literal["vla", "copilot", "teleop", "hold"]
