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
