"""Procedural 22-DoF hand (DESIGN §2): capsule links, fingertip F/T sites, position actuators.

Hand frame (both sides): origin at the wrist, +x toward the fingers, +z out of the palm face.
The thumb sits on the ``t``-side of the palm, ``t = -1`` (−y) for the right hand and ``+1`` for
the left, so the two hands are mirror images. Positive flexion curls a finger toward +z (the palm
side); positive ``mcp_aa`` spreads a finger toward the thumb. Thumb ``cmc_fe`` sweeps the thumb
across the palm, ``cmc_aa`` lifts it out of the palm plane (palmar abduction).

Each distal link carries a joint-less fingertip body ``{side}_{finger}_tip`` that owns the distal
collision capsule, so its ``force``/``torque`` sensors (site ``{side}_{finger}_tip``, x along the
finger, z out of the pad) measure every contact on the distal phalanx.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from services.common import embodiment as emb

HAND_CONTYPE: Final = 1
OBJECT_CONTYPE: Final = 2
WORLD_CONTYPE: Final = 4
ARM_CONTYPE: Final = 8


@dataclass(frozen=True)
class JointSpec:
    """Range (rad), PD gains (N·m/rad, N·m·s/rad) and torque limit (N·m) of one hand joint."""

    lo: float
    hi: float
    kp: float
    kv: float
    tau: float


_FLEX = JointSpec(-0.35, 1.6, 1.5, 0.06, 1.2)
_SPREAD = JointSpec(-0.35, 0.35, 1.0, 0.04, 0.8)
_PIP = JointSpec(0.0, 1.9, 1.0, 0.04, 0.8)
_DIP = JointSpec(0.0, 1.4, 0.8, 0.03, 0.6)

JOINT_SPECS: Final[dict[str, JointSpec]] = {
    "thumb_cmc_fe": JointSpec(-0.3, 1.2, 2.0, 0.08, 1.5),
    "thumb_cmc_aa": JointSpec(-0.2, 1.3, 2.0, 0.08, 1.5),
    "thumb_mcp_fe": JointSpec(-0.2, 1.0, 1.5, 0.06, 1.2),
    "thumb_mcp_aa": JointSpec(-0.35, 0.35, 1.0, 0.04, 0.8),
    "thumb_ip": JointSpec(-0.2, 1.4, 1.0, 0.04, 0.8),
    **{f"{f}_mcp_fe": _FLEX for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_mcp_aa": _SPREAD for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_pip": _PIP for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_dip": _DIP for f in ("index", "middle", "ring", "pinky")},
    "pinky_cmc": JointSpec(0.0, 0.5, 1.5, 0.06, 1.2),
}
"""Per hand-joint suffix; keys cover ``emb.HAND_JOINT_SUFFIXES`` exactly."""

# Finger geometry: MCP position in the hand frame (y given on the thumb side, times t) and
# (length, radius) of proximal, middle, distal links. Roughly a large human hand.
_FINGERS: Final[dict[str, tuple[tuple[float, float, float], tuple[tuple[float, float], ...]]]] = {
    "index": ((0.094, 0.027, 0.0), ((0.046, 0.0095), (0.027, 0.0088), (0.022, 0.0082))),
    "middle": ((0.097, 0.009, 0.0), ((0.050, 0.0095), (0.031, 0.0088), (0.024, 0.0082))),
    "ring": ((0.094, -0.009, 0.0), ((0.047, 0.0092), (0.029, 0.0085), (0.023, 0.0080))),
    "pinky": ((0.052, 0.0, 0.0), ((0.036, 0.0085), (0.022, 0.0080), (0.020, 0.0075))),
}
_PINKY_CMC: Final = (0.035, -0.028, 0.0)  # metacarpal base; it runs 0.052 along +x to the MCP
_THUMB_BASE: Final = (0.024, 0.028, -0.002)
_THUMB_YAW: Final = 0.95  # rad, thumb metacarpal direction from +x toward the thumb side
_THUMB_LINKS: Final = ((0.044, 0.0110), (0.034, 0.0100), (0.028, 0.0095))
PALM_HALF_THICKNESS: Final = 0.011

DEFAULT_GRASP: Final[dict[str, float]] = {
    "thumb_cmc_fe": 0.35,
    "thumb_cmc_aa": 0.55,
    "thumb_mcp_fe": 0.35,
    "thumb_mcp_aa": 0.0,
    "thumb_ip": 0.35,
    **{f"{f}_mcp_fe": 0.55 for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_mcp_aa": 0.0 for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_pip": 0.75 for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_dip": 0.45 for f in ("index", "middle", "ring", "pinky")},
    "pinky_cmc": 0.15,
}
"""A cupping posture: the fingers cage an object resting on the palm (scenes scale it per object)."""


def _v(*xs: float) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


def _joint(side: str, suffix: str, axis: tuple[float, float, float]) -> str:
    s = JOINT_SPECS[suffix]
    return f'<joint name="{side}_{suffix}" class="hand_joint" axis="{_v(*axis)}" range="{_v(s.lo, s.hi)}"/>'


def _link(length: float, radius: float) -> str:
    return f'<geom class="hand_link" fromto="0 0 0 {_v(length)} 0 0" size="{_v(radius)}"/>'


def _tip(side: str, finger: str, length: float, radius: float, pad_axes: str) -> str:
    """The fingertip body: owns the distal collision capsule and the F/T site at the pad."""
    name = emb.fingertip_name(side, finger)  # type: ignore[arg-type]
    return (
        f'<body name="{name}">'
        f'<geom name="{name}" class="hand_tip" fromto="0 0 0 {_v(length)} 0 0" size="{_v(radius)}"/>'
        f'<site name="{name}" pos="{_v(0.6 * length)} 0 0" xyaxes="{pad_axes}" size="0.004" rgba="1 0.3 0.3 1"/>'
        "</body>"
    )


def _finger(side: str, finger: str, t: float) -> str:
    (x, y, z), ((l1, r1), (l2, r2), (l3, r3)) = _FINGERS[finger]
    flex, spread = (0, -1, 0), (0, 0, t)
    distal = (
        f'<body name="{side}_{finger}_distal" pos="{_v(l2)} 0 0">'
        + _joint(side, f"{finger}_dip", flex)
        + _tip(side, finger, l3, r3, "1 0 0 0 1 0")
        + "</body>"
    )
    middle = (
        f'<body name="{side}_{finger}_middle" pos="{_v(l1)} 0 0">'
        + _joint(side, f"{finger}_pip", flex)
        + _link(l2, r2)
        + distal
        + "</body>"
    )
    proximal = (
        _joint(side, f"{finger}_mcp_fe", flex) + _joint(side, f"{finger}_mcp_aa", spread) + _link(l1, r1) + middle
    )
    if finger != "pinky":
        return f'<body name="{side}_{finger}_proximal" pos="{_v(x, t * y, z)}">{proximal}</body>'
    cx, cy, cz = _PINKY_CMC
    return (
        f'<body name="{side}_pinky_metacarpal" pos="{_v(cx, t * cy, cz)}">'
        + _joint(side, "pinky_cmc", (-t, 0, 0))
        + f'<geom class="hand_link" fromto="0 0 0 {_v(x)} 0 0" size="0.011"/>'
        + f'<body name="{side}_pinky_proximal" pos="{_v(x)} 0 0">{proximal}</body>'
        + "</body>"
    )


def _thumb(side: str, t: float) -> str:
    (l1, r1), (l2, r2), (l3, r3) = _THUMB_LINKS
    sweep, lift = (0, 0, -t), (0, -1, 0)
    x, y, z = _THUMB_BASE
    distal = (
        f'<body name="{side}_thumb_distal" pos="{_v(l2)} 0 0">'
        + _joint(side, "thumb_ip", sweep)
        + _tip(side, "thumb", l3, r3, f"1 0 0 0 0 {_v(t)}")
        + "</body>"
    )
    proximal = (
        f'<body name="{side}_thumb_proximal" pos="{_v(l1)} 0 0">'
        + _joint(side, "thumb_mcp_fe", sweep)
        + _joint(side, "thumb_mcp_aa", lift)
        + _link(l2, r2)
        + distal
        + "</body>"
    )
    return (
        f'<body name="{side}_thumb_metacarpal" pos="{_v(x, t * y, z)}" euler="0 0 {_v(t * _THUMB_YAW)}">'
        + _joint(side, "thumb_cmc_fe", sweep)
        + _joint(side, "thumb_cmc_aa", lift)
        + _link(l1, r1)
        + proximal
        + "</body>"
    )


def thumb_sign(side: str) -> float:
    """``t``: +1 when the thumb is on the +y side of the hand frame (left hand), −1 otherwise."""
    return 1.0 if side == "left" else -1.0


def hand_body(side: str, pos: str = "0 0 0", orient: str = "", camera: str = "") -> str:
    """MJCF ``<body name="{side}_hand">`` subtree (palm + 5 fingers); ``orient`` e.g. ``quat="..."``.

    ``camera`` is extra MJCF placed in the palm body (e.g. the wrist camera).
    """
    t = thumb_sign(side)
    h = PALM_HALF_THICKNESS
    palm = (
        f'<geom name="{side}_palm" class="hand_link" type="box" pos="{_v(0.048, t * 0.011, 0)}" '
        f'size="{_v(0.048, 0.029, h)}"/>'
        # the heel of the palm (thenar/hypothenar pads): keeps a resting object from rolling off the wrist
        f'<geom name="{side}_palm_heel" class="hand_link" fromto="{_v(0.016, -0.034, 0.008, 0.016, 0.034, 0.008)}" '
        'size="0.016"/>'
        f'<site name="{side}_palm_center" pos="{_v(0.055, 0, h)}" size="0.004" rgba="0.3 1 0.3 1"/>'
    )
    fingers = _thumb(side, t) + "".join(_finger(side, f, t) for f in emb.FINGERS[1:])
    return (
        f'<body name="{side}_hand" pos="{pos}" {orient}>'
        f'<inertial pos="0.05 0 0" mass="0.35" diaginertia="3e-4 4e-4 6e-4"/>'
        f"{palm}{camera}{fingers}</body>"
    )


def hand_actuators(side: str) -> str:
    """Position actuators for the 22 hand joints, in contract order."""
    out = []
    for suffix in emb.HAND_JOINT_SUFFIXES:
        s = JOINT_SPECS[suffix]
        out.append(
            f'<position name="{side}_{suffix}" joint="{side}_{suffix}" kp="{_v(s.kp)}" kv="{_v(s.kv)}" '
            f'ctrlrange="{_v(s.lo, s.hi)}" forcerange="{_v(-s.tau, s.tau)}"/>'
        )
    return "".join(out)


def hand_sensors(side: str) -> str:
    """Fingertip force + torque sensors, thumb..pinky, each named after its site."""
    out = []
    for f in emb.FINGERS:
        n = emb.fingertip_name(side, f)  # type: ignore[arg-type]
        out.append(f'<force name="{n}_force" site="{n}"/><torque name="{n}_torque" site="{n}"/>')
    return "".join(out)


HAND_DEFAULTS: Final = f"""
<default class="hand_joint"><joint damping="0.01" armature="0.001" frictionloss="0.001"/></default>
<default class="hand_link"><geom type="capsule" density="1100" contype="{HAND_CONTYPE}"
  conaffinity="{WORLD_CONTYPE}" friction="1.0 0.01 0.0002" rgba="0.25 0.27 0.3 1" group="0"/></default>
<default class="hand_tip"><geom type="capsule" density="1100" contype="{HAND_CONTYPE}"
  conaffinity="{WORLD_CONTYPE}" friction="1.0 0.01 0.0002" rgba="0.85 0.55 0.4 1" group="0"/></default>
"""
"""``<default>`` classes the hand uses; scenes paste this inside their ``<default>`` block."""


PINCH_CENTRE: Final = (0.062, -0.018, 0.022)
"""Where the :func:`pinch` synergy's grip closes, m, in the right palm site's frame (x along the fingers, z out of
the palm): index and middle hook down in front of it, the thumb opposes them from the wrist side, all three pads
at this depth below the palm face (the left hand mirrors y)."""

_PINCH_ANCHORS: Final = (
    (0.050, (0.074, 0.722, 0.102, -0.142, 1.151, 0.280, 0.167, 0.981, 1.000, 1.400)),
    (0.040, (-0.066, 1.109, 0.260, -0.207, 1.406, 0.384, 0.296, 0.772, 1.000, 1.382)),
    (0.030, (-0.128, 1.388, 0.377, -0.228, 1.622, 0.471, 0.332, 0.655, 1.000, 0.869)),
    (0.020, (-0.134, 1.618, 0.471, -0.202, 1.809, 0.543, 0.481, 0.524, 0.847, 0.516)),
    (0.010, (-0.081, 1.811, 0.545, -0.088, 1.900, 0.798, 0.739, 0.417, 0.482, 0.265)),
)
"""``(half-aperture m, joint angles)`` solved so the fingertip sites sit ``±half-aperture`` along x from
:data:`PINCH_CENTRE`; the angles are those of :data:`_PINCH_JOINTS`."""
_PINCH_JOINTS: Final = (
    *("index_mcp_fe", "index_pip", "index_dip", "middle_mcp_fe", "middle_pip", "middle_dip"),
    *("thumb_cmc_fe", "thumb_cmc_aa", "thumb_mcp_fe", "thumb_ip"),
)


def pinch(half_aperture: float) -> dict[str, float]:
    """A top-down tripod pinch: thumb against index + middle across :data:`PINCH_CENTRE`, ring and pinky flat.

    ``half_aperture`` (m, clipped to 0.01–0.05) is each side's fingertip-site distance from the centre along the
    fingers' axis; closing it past an object's half-width squeezes it. Linear between the solved anchors.
    """
    widths = np.array([w for w, _ in _PINCH_ANCHORS])[::-1]
    angles = np.array([q for _, q in _PINCH_ANCHORS])[::-1]
    out = dict.fromkeys(JOINT_SPECS, 0.0)
    for k, joint in enumerate(_PINCH_JOINTS):
        out[joint] = float(np.interp(half_aperture, widths, angles[:, k]))
    return out


CHARGER_PINCH_LIFT: Final = -0.35
"""``mcp_fe`` of the ring and little finger in :func:`charger_pinch`, rad: bent back (toward the hand's back) to
the joint limit."""


def charger_pinch(half_aperture: float) -> dict[str, float]:
    """:func:`pinch` with the ring and little finger bent back out of the way instead of flat.

    With the palm down and a plug's prongs out past the little finger, flat ring and little fingers hang over
    the socket's housing; bent back they clear it by about 2 cm more.
    """
    out = pinch(half_aperture)
    for finger in ("ring", "pinky"):
        out[f"{finger}_mcp_fe"] = CHARGER_PINCH_LIFT
    return out


PEEL_POWER_GRASP: Final[dict[str, float]] = {
    **{f"{f}_mcp_fe": 1.4 for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_pip": 1.8 for f in ("index", "middle", "ring", "pinky")},
    **{f"{f}_dip": 1.3 for f in ("index", "middle", "ring", "pinky")},
    "thumb_cmc_fe": 0.9,
    "thumb_cmc_aa": 0.6,
    "thumb_mcp_fe": 0.7,
    "thumb_ip": 0.7,
}
"""The :func:`peel_power_grasp` closed posture (rad): the four fingers curl past where they meet a 22 mm handle
lying across the palm, the thumb closes over the index, so the PD keeps pressing (its torque limit sets the grip)."""


def peel_power_grasp(closure: float) -> dict[str, float]:
    """A power grasp of a handle across the palm, ``closure`` 0 (flat) .. 1 (:data:`PEEL_POWER_GRASP`)."""
    c = float(np.clip(closure, 0.0, 1.0))
    out = dict.fromkeys(JOINT_SPECS, 0.0)
    for joint, q in PEEL_POWER_GRASP.items():
        out[joint] = c * q
    return out


def tube_pinch(half_aperture: float) -> dict[str, float]:
    """:func:`pinch` that keeps closing below its 10 mm anchor, for a squeeze that loads an 18 mm tube harder.

    Below 10 mm each joint goes on along the 10–20 mm anchors' slope, clipped to its range; the fingers stop on
    the glass long before, so a smaller ``half_aperture`` only raises the PD's grip torque.
    """
    out = pinch(max(half_aperture, 0.010))
    if half_aperture >= 0.010:
        return out
    (_, lo), (_, hi) = _PINCH_ANCHORS[-1], _PINCH_ANCHORS[-2]
    for k, joint in enumerate(_PINCH_JOINTS):
        q = lo[k] + (0.010 - half_aperture) * (lo[k] - hi[k]) / 0.010
        out[joint] = float(np.clip(q, JOINT_SPECS[joint].lo, JOINT_SPECS[joint].hi))
    return out


def targets(shape: dict[str, float]) -> np.ndarray:
    """A grasp shape (joint suffix -> rad, e.g. :func:`pinch`'s) as the ``[22]`` hand target vector of either hand."""
    return np.array([shape[s] for s in emb.HAND_JOINT_SUFFIXES])
