"""Free objects with real sizes and masses, as MJCF bodies with exact inertials."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from services.common.names import lookup
from sim.hand import ARM_CONTYPE, HAND_CONTYPE, OBJECT_CONTYPE, WORLD_CONTYPE

OBJECT_DEFAULTS: Final = f"""
<default class="object"><geom contype="{OBJECT_CONTYPE}"
  conaffinity="{HAND_CONTYPE | OBJECT_CONTYPE | WORLD_CONTYPE | ARM_CONTYPE}" condim="4" priority="1"
  solref="0.01 1" solimp="0.95 0.99 0.001"/></default>
<default class="object_visual"><geom contype="0" conaffinity="0" group="1" mass="0"/></default>
"""
"""Objects collide with everything; their contacts win on priority (friction, condim) and are stiff."""


@dataclass(frozen=True)
class ObjectSpec:
    """A free object.

    Attributes:
        name: registry key.
        radius: nominal radius in m (the bounding radius for non-spheres).
        mass: kg.
        friction: sliding friction coefficient (torsional/rolling derived from it).
        shape: ``sphere`` (one sphere geom) or ``apple`` (a union of spheres inside a visual ellipsoid).
        shell: inertia factor, ``I = shell·m·r²`` (2/3 thin shell, 2/5 solid ball).
        rgba: colour.
        com_max: largest plausible CoM offset per axis, m (caps the randomization).
    """

    name: str
    radius: float
    mass: float
    friction: float
    shape: Literal["sphere", "apple", "box", "cylinder"] = "sphere"
    shell: float = 0.4
    rgba: str = "0.9 0.9 0.9 1"
    com_max: float = 0.005


OBJECTS: Final[dict[str, ObjectSpec]] = {
    "pingpong": ObjectSpec("pingpong", 0.020, 0.0027, 0.6, shell=2 / 3, rgba="1 0.55 0.1 1", com_max=0.001),
    "tennis": ObjectSpec("tennis", 0.033, 0.058, 0.9, shell=0.55, rgba="0.8 0.95 0.2 1", com_max=0.002),
    "apple": ObjectSpec("apple", 0.041, 0.180, 0.7, shape="apple", shell=0.4, rgba="0.75 0.1 0.1 1"),
    "cube": ObjectSpec("cube", 0.025, 0.10, 0.8, shape="box", rgba="0.2 0.4 0.9 1"),
    "can": ObjectSpec("can", 0.033, 0.20, 0.6, shape="cylinder", rgba="0.7 0.7 0.75 1"),
}

# Apple collision: a core sphere over a tripod of lower lobes, so it sits upright on a flat palm;
# outer radius 0.041 m at the waist, 0.037 m half-height (plus the stem).
_APPLE_CORE: Final = (0.0, 0.0, 0.002, 0.035)
_APPLE_LOBES: Final = tuple((0.011 * np.cos(a), 0.011 * np.sin(a), -0.007, 0.030) for a in (0.0, 2.094, 4.189))


def _geoms(spec: ObjectSpec, name: str, scale: float) -> str:
    r = spec.radius * scale
    f = f'friction="{spec.friction:.4g} {0.01 * spec.friction:.4g} {0.0002 * spec.friction:.4g}"'
    if spec.shape == "sphere":
        return f'<geom name="{name}" class="object" type="sphere" size="{r:.5g}" rgba="{spec.rgba}" {f}/>'
    if spec.shape == "box":
        return f'<geom name="{name}" class="object" type="box" size="{r:.5g} {r:.5g} {r:.5g}" rgba="{spec.rgba}" {f}/>'
    if spec.shape == "cylinder":
        return (
            f'<geom name="{name}" class="object" type="cylinder" size="{r:.5g} {1.8 * r:.5g}" rgba="{spec.rgba}" {f}/>'
        )
    k = scale
    parts = []
    for i, (x, y, z, rr) in enumerate((_APPLE_CORE, *_APPLE_LOBES)):
        parts.append(
            f'<geom name="{name}{"" if i == 0 else f"_lobe{i}"}" class="object" type="sphere" '
            f'pos="{x * k:.5g} {y * k:.5g} {z * k:.5g}" size="{rr * k:.5g}" rgba="0 0 0 0" {f}/>'
        )
    parts.append(
        f'<geom name="{name}_skin" class="object_visual" type="ellipsoid" size="{r:.5g} {r:.5g} {0.9 * r:.5g}" '
        f'rgba="{spec.rgba}"/>'
        f'<geom name="{name}_stem" class="object_visual" type="capsule" fromto="0 0 {0.8 * r:.5g} 0.002 0 '
        f'{1.05 * r:.5g}" size="{0.0025 * k:.5g}" rgba="0.35 0.2 0.08 1"/>'
    )
    return "".join(parts)


def inertia(spec: ObjectSpec, scale: float = 1.0) -> tuple[float, float, float]:
    """Principal moments (kg·m²) of the object at ``scale`` and nominal mass."""
    r = spec.radius * scale
    i = spec.shell * spec.mass * r * r
    if spec.shape == "cylinder":
        h = 1.8 * r
        return (
            spec.mass * (3 * r * r + 4 * h * h) / 12,
            spec.mass * (3 * r * r + 4 * h * h) / 12,
            0.5 * spec.mass * r * r,
        )
    if spec.shape == "box":
        i = spec.mass * (2 * r) ** 2 / 6
    return (i, i, i)


def object_body(spec: ObjectSpec, name: str, pos: str, scale: float = 1.0) -> str:
    """MJCF body with a free joint named ``name`` and an exact inertial."""
    ix, iy, iz = inertia(spec, scale)
    return (
        f'<body name="{name}" pos="{pos}"><freejoint name="{name}"/>'
        f'<inertial pos="0 0 0" mass="{spec.mass:.6g}" diaginertia="{ix:.6g} {iy:.6g} {iz:.6g}"/>'
        f"{_geoms(spec, name, scale)}</body>"
    )


def get_object(name: str) -> ObjectSpec:
    """Look up an object.

    Raises:
        UnknownNameError: no object has that name (a ``KeyError``); the message offers the closest.
    """
    return lookup(OBJECTS, name, "object")


@dataclass(frozen=True)
class GearSpec:
    """A spur gear with a bore, for ``gears``: a ring of boxes around the hole (MuJoCo has no concave geoms).

    Attributes:
        name: registry key.
        radius: outer radius of the ring (the root circle; the teeth are visual), m.
        bore: bore radius, m: the ring's inner faces sit this far from the axis (a regular polygon's inradius).
        height: thickness along the axis, m.
        mass: kg.
        friction: sliding friction coefficient.
        rgba: colour.
        segments: boxes in the ring.
    """

    name: str
    radius: float
    bore: float
    height: float
    mass: float
    friction: float = 0.8
    rgba: str = "0.9 0.9 0.9 1"
    segments: int = 12


GEARS: Final[dict[str, GearSpec]] = {
    "gear_small": GearSpec("gear_small", 0.018, 0.0045, 0.040, 0.040, rgba="0.95 0.75 0.1 1"),
    "gear_medium": GearSpec("gear_medium", 0.022, 0.0060, 0.040, 0.060, rgba="0.2 0.65 0.3 1"),
    "gear_large": GearSpec("gear_large", 0.026, 0.0075, 0.040, 0.085, rgba="0.25 0.4 0.9 1"),
}


def gear_body(spec: GearSpec, pos: str) -> str:
    """MJCF body with a free joint named ``spec.name``; its frame sits at the gear's centre, z along the axis."""
    n, r_in, r_out, h = spec.segments, spec.bore, spec.radius, spec.height / 2
    half_w = r_out * np.tan(np.pi / n)  # each box covers its sector out to the outer radius
    f = f'friction="{spec.friction:.4g} {0.01 * spec.friction:.4g} {0.0002 * spec.friction:.4g}"'
    parts = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = (r_in + r_out) / 2
        parts.append(
            f'<geom name="{spec.name}_ring{i}" class="object" type="box" '
            f'pos="{c * np.cos(a):.5g} {c * np.sin(a):.5g} 0" '
            f'euler="0 0 {a:.5g}" size="{(r_out - r_in) / 2:.5g} {half_w:.5g} {h:.5g}" rgba="{spec.rgba}" {f}/>'
        )
        b = a + np.pi / n  # a tooth between two ring boxes, drawn only
        parts.append(
            f'<geom class="object_visual" type="box" pos="{(r_out + 0.002) * np.cos(b):.5g} '
            f'{(r_out + 0.002) * np.sin(b):.5g} 0" euler="0 0 {b:.5g}" size="0.003 0.0025 {0.9 * h:.5g}" '
            f'rgba="{spec.rgba}"/>'
        )
    # a thick-walled cylinder's inertia, about its centre
    m, r2 = spec.mass, r_in**2 + r_out**2
    ixx, izz = m * (3 * r2 + 4 * h * h) / 12, m * r2 / 2
    return (
        f'<body name="{spec.name}" pos="{pos}"><freejoint name="{spec.name}"/>'
        f'<inertial pos="0 0 0" mass="{m:.6g}" diaginertia="{ixx:.6g} {ixx:.6g} {izz:.6g}"/>{"".join(parts)}</body>'
    )


def get_gear(name: str) -> GearSpec:
    """Look up a gear.

    Raises:
        UnknownNameError: no gear has that name (a ``KeyError``); the message offers the closest.
    """
    return lookup(GEARS, name, "gear")


@dataclass(frozen=True)
class ChargerSpec:
    """A wall charger for ``charger``: a box body with two flat blade prongs out of its ``-y`` face.

    Its frame sits at the body's centre; the prongs run along ``-y`` and sit side by side along ``x``.

    Attributes:
        name: registry key (also the body and free joint name).
        body_half: ``(x, y, z)`` half sizes of the body box, m.
        prong_half: ``(x, y, z)`` half sizes of one blade: thickness, length, width, m.
        prong_pitch: centre distance between the two blades along ``x``, m.
        prong_z: height of the blades' centres in the charger frame, m (0: centred on the face, near the height where
            a top-down pinch holds the body, so the insertion force turns it little in the hand).
        mass: kg (the body's; the prongs are light metal and folded into it).
        friction: sliding friction of the plastic body.
        prong_friction: sliding friction of the blades.
        rgba: colour of the body.
    """

    name: str = "charger"
    body_half: tuple[float, float, float] = (0.025, 0.020, 0.025)
    prong_half: tuple[float, float, float] = (0.001, 0.008, 0.003)
    prong_pitch: float = 0.0127
    prong_z: float = 0.0
    mass: float = 0.06
    friction: float = 1.0
    prong_friction: float = 0.5
    rgba: str = "0.93 0.93 0.9 1"

    @property
    def prong_x(self) -> tuple[float, float]:
        """The two blades' centres along ``x`` in the charger frame, m."""
        return (-self.prong_pitch / 2, self.prong_pitch / 2)

    @property
    def prong_length(self) -> float:
        return 2 * self.prong_half[1]

    @property
    def tip_y(self) -> float:
        """Where the blade tips sit along the charger's ``y``, m (negative: the prongs point along ``-y``)."""
        return -self.body_half[1] - self.prong_length


CHARGER: Final = ChargerSpec()


def charger_body(spec: ChargerSpec, pos: str) -> str:
    """MJCF body with a free joint named ``spec.name``: the body box and its two blade prongs (all collide)."""
    bx, by, bz = spec.body_half
    px, py, pz = spec.prong_half
    f = f'friction="{spec.friction:.4g} {0.01 * spec.friction:.4g} {0.0002 * spec.friction:.4g}"'
    fp = f'friction="{spec.prong_friction:.4g} {0.01 * spec.prong_friction:.4g} 0.0001"'
    prongs = "".join(
        f'<geom name="{spec.name}_prong{i}" class="object" type="box" pos="{x:.5g} {-by - py:.5g} {spec.prong_z:.5g}" '
        f'size="{px:.5g} {py:.5g} {pz:.5g}" rgba="0.8 0.7 0.35 1" {fp}/>'
        for i, x in enumerate(spec.prong_x)
    )
    m = spec.mass
    ixx, iyy, izz = (m * (a * a + b * b) / 3 for a, b in ((by, bz), (bx, bz), (bx, by)))  # box: m (a² + b²) / 3
    return (
        f'<body name="{spec.name}" pos="{pos}"><freejoint name="{spec.name}"/>'
        f'<inertial pos="0 0 0" mass="{m:.6g}" diaginertia="{ixx:.6g} {iyy:.6g} {izz:.6g}"/>'
        f'<geom name="{spec.name}_body" class="object" type="box" size="{bx:.5g} {by:.5g} {bz:.5g}" '
        f'rgba="{spec.rgba}" {f}/>{prongs}</body>'
    )


@dataclass(frozen=True)
class TubeSpec:
    """A test tube for ``tubes``: one capsule (a round closed end and a rounded rim), drawn with a coloured rim.

    Its frame sits at the tube's centre with ``+z`` toward the open end: the tube stands upright when its ``z``
    points up, inverted when it points down.

    Attributes:
        name: registry key (also the body and free joint name).
        radius: outer radius, m.
        length: end to end, m.
        mass: kg.
        friction: sliding friction coefficient (glass).
        rgba: colour of the glass.
    """

    name: str = "tube"
    radius: float = 0.009
    length: float = 0.10
    mass: float = 0.015
    friction: float = 1.0
    rgba: str = "0.75 0.88 0.95 1"


TUBE: Final = TubeSpec()


def tube_body(spec: TubeSpec, pos: str, quat: str = "1 0 0 0") -> str:
    """MJCF body with a free joint named ``spec.name``: a capsule along its ``z``, a red rim at the open ``+z`` end."""
    r, h = spec.radius, spec.length / 2
    f = f'friction="{spec.friction:.4g} {0.01 * spec.friction:.4g} {0.0002 * spec.friction:.4g}"'
    m = spec.mass
    ixx, izz = m * (3 * r * r + 4 * h * h) / 12, m * r * r / 2  # a solid cylinder of the tube's length
    return (
        f'<body name="{spec.name}" pos="{pos}" quat="{quat}"><freejoint name="{spec.name}"/>'
        f'<inertial pos="0 0 0" mass="{m:.6g}" diaginertia="{ixx:.6g} {ixx:.6g} {izz:.6g}"/>'
        f'<geom name="{spec.name}" class="object" type="capsule" size="{r:.5g} {h - r:.5g}" rgba="{spec.rgba}" {f}/>'
        f'<geom class="object_visual" type="cylinder" pos="0 0 {h - r:.5g}" size="{r + 0.0008:.5g} 0.004" '
        'rgba="0.85 0.15 0.1 1"/></body>'
    )


@dataclass(frozen=True)
class PeelerSpec:
    """A Y-peeler for ``apple_peeling``: a flat handle along the body's z, a neck up from its top, a shank out
    along the body's +y, and a fork holding the blade bar along x at the shank's end.

    The handle's cross-section is a stadium, wide along x (the blade's direction) and thin along y (the
    shank's), like a moulded peeler handle: held upright in a fist with its flat side on the palm, it resists
    turning about its own axis by its shape, not by friction alone, and it keys its yaw in the holder.
    Held so, the blade sits ``blade_reach`` ahead of the handle's axis and ``blade_height`` above its end,
    so the fist stays clear of the apple and of the hand holding it; the shank points at the surface, so the
    normal force pushes the handle into the palm.

    Attributes:
        handle_length: the handle, from the body origin up, m.
        handle_radius, handle_half_width: the stadium's half-thickness (along y) and the offset of its two
            round edges' axes from the handle's axis (along x), m.
        blade_half, blade_radius: the blade bar's half-length (along x) and radius, m.
        blade_height: the blade bar's height above the body origin, m.
        blade_reach: the blade bar's offset along the body's +y from the handle's axis, m.
        fork: the fork's depth behind the blade bar, m.
        fork_rise: the shank's and the fork's base's height above the blade bar (the fork's arms slope down
            to the bar's ends, so the frame stays clear of fingers holding the apple below the cut), m.
        mass: kg. friction: the blade's sliding friction (a wet apple's skin under steel is slippery); the
            blade's geom outranks the apple's (priority 2), so its friction and condim 3 rule their contacts.
    """

    handle_length: float = 0.10
    handle_radius: float = 0.011
    handle_half_width: float = 0.005
    blade_half: float = 0.02
    blade_radius: float = 0.002
    blade_height: float = 0.13
    blade_reach: float = 0.08
    fork: float = 0.02
    fork_rise: float = 0.015
    mass: float = 0.06
    friction: float = 0.3

    @property
    def handle_half_extent(self) -> tuple[float, float]:
        """The handle's half-extent across x and y, m (what the holder's socket keys)."""
        return self.handle_half_width + self.handle_radius, self.handle_radius


PEELER: Final = PeelerSpec()
PEELER_BODY: Final = "peeler"
PEELER_BLADE: Final = "peeler_blade"


def _peeler_handle(spec: PeelerSpec) -> str:
    """The stadium handle: two round edges (capsules along z) and the flat slab between them."""
    hl, hr, w = spec.handle_length, spec.handle_radius, spec.handle_half_width
    rubber = 'class="object" rgba="0.15 0.45 0.2 1" condim="4" friction="1.5 0.01 0.0002"'
    edges = "".join(
        f'<geom name="peeler_handle{"_b" if s > 0 else ""}" {rubber} type="capsule" '
        f'fromto="{s * w:.4g} 0 {hr:.4g} {s * w:.4g} 0 {hl:.4g}" size="{hr:.4g}"/>'
        for s in (-1, 1)
    )
    slab = f'<geom {rubber} type="box" pos="0 0 {0.5 * (hl + hr):.4g}" size="{w:.4g} {hr:.4g} {0.5 * (hl - hr):.4g}"/>'
    return edges + slab


def peeler_body(spec: PeelerSpec, pos: str) -> str:
    """MJCF body with a free joint named ``peeler``; the blade geom is ``peeler_blade``."""
    hl, bh, bz, y = spec.handle_length, spec.blade_half, spec.blade_height, spec.blade_reach
    yf, zf = y - spec.fork, bz + spec.fork_rise
    steel = 'class="object" type="capsule" size="0.0025" rgba="0.7 0.7 0.75 1"'
    rods = [(0, 0, hl, 0, 0, zf), (0, 0, zf, 0, yf, zf), (-bh, yf, zf, bh, yf, zf)]  # neck, shank, fork's base
    rods += [(s * bh, yf, zf, s * bh, y - 0.003, bz) for s in (-1, 1)]  # the fork's arms down to the bar's ends
    frame = "".join(f'<geom {steel} fromto="{" ".join(f"{v:.4g}" for v in r)}"/>' for r in rods)
    f = f'friction="{spec.friction:.4g} 0.005 0.0001"'
    return (
        f'<body name="{PEELER_BODY}" pos="{pos}"><freejoint name="{PEELER_BODY}"/>'
        f'<inertial pos="0 0 {0.5 * hl:.4g}" mass="{spec.mass:.4g}" diaginertia="8e-5 6e-5 2e-5"/>'
        f"{_peeler_handle(spec)}{frame}"
        f'<geom name="{PEELER_BLADE}" class="object" type="capsule" '
        f'fromto="{-bh:.4g} {y:.4g} {bz:.4g} {bh:.4g} {y:.4g} '
        f'{bz:.4g}" size="{spec.blade_radius:.4g}" priority="2" condim="3" {f} rgba="0.85 0.85 0.9 1"/>'
        "</body>"
    )
