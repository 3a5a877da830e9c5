"""Scene registry: ``tabletop``, ``gears``, ``charger``, ``tubes``, ``peeling`` and ``inhand/{pingpong,tennis,apple}``.

spec = get_scene("inhand/apple"); model = mujoco.MjModel.from_xml_string(spec.xml())
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import mujoco
import numpy as np

from services.common.names import lookup
from sim.objects import get_object
from sim.scenes import inhand
from sim.scenes.charger import charger_xml, reset_charger
from sim.scenes.gears import gears_xml, reset_gears
from sim.scenes.peeling import peeling_xml, reset_peeling
from sim.scenes.tabletop import reset_tabletop, tabletop_xml
from sim.scenes.tubes import reset_tubes, tubes_xml


@dataclass(frozen=True)
class SceneSpec:
    """A registered scene.

    Attributes:
        name: registry key.
        xml: builds the MJCF string.
        reset: ``reset(model, data, rng)`` puts a randomized initial state into ``data``.
        obj: the object of an in-hand scene (rotation and drop detection apply), else None.
    """

    name: str
    xml: Callable[[], str]
    reset: Callable[[mujoco.MjModel, mujoco.MjData, np.random.Generator], None]
    obj: str | None = None


def _inhand_reset(obj: str) -> Callable[[mujoco.MjModel, mujoco.MjData, np.random.Generator], None]:
    spec = get_object(obj)

    def reset(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        idx = inhand.InHandIndex.of(model)
        upright = 0.2 if spec.shape != "sphere" else None
        rest = inhand.rest_position(spec)
        inhand.sample_grasp(model, data, idx, inhand.grasp_pose(obj), rest, spec.radius, rng, upright=upright)
        data.time = 0.0

    return reset


SCENES: Final[dict[str, SceneSpec]] = {
    "tabletop": SceneSpec("tabletop", tabletop_xml, reset_tabletop),
    "gears": SceneSpec("gears", gears_xml, reset_gears),
    "charger": SceneSpec("charger", charger_xml, reset_charger),
    "tubes": SceneSpec("tubes", tubes_xml, reset_tubes),
    "peeling": SceneSpec("peeling", peeling_xml, reset_peeling),
    **{
        f"inhand/{o}": SceneSpec(f"inhand/{o}", functools.partial(inhand.inhand_xml, o), _inhand_reset(o), obj=o)
        for o in ("pingpong", "tennis", "apple")
    },
}


def get_scene(name: str) -> SceneSpec:
    """A scene by name.

    Raises:
        UnknownNameError: no scene has that name (a ``KeyError``); the message offers the closest.
    """
    return lookup(SCENES, name, "scene")
