"""Left ↔ right: the two hands are mirror images across their hand frame's xz plane (DESIGN §2).

Both hands use one joint convention (positive flexion toward the palm, positive spread toward the thumb, the
thumb on the hand frame's ``±y`` side), so the same joint vector makes mirror-image poses: joint positions,
targets and deltas map to themselves. What changes sign is what a reflection ``y → −y`` flips:

- each fingertip wrench (sensor frame x along the finger, z out of the pad): force ``(x, −y, z)``, torque
  ``(−x, y, −z)`` (a torque is an axial vector);
- a rotation axis, likewise axial: ``x± ↔ x∓``, ``y±`` unchanged, ``z± ↔ z∓``. Turning an object
  counter-clockwise seen from above (``z+``) in the left palm is the mirror of turning it clockwise (``z−``)
  in the right palm.

``tests/copilot_server/test_mirror.py`` checks these against the simulator: the left in-hand stand, started
from the mirrored state and driven with the same targets, reproduces the right one to 1e-9.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from services.common import embodiment as emb
from services.common.types import HandObservation

WRENCH_MIRROR: Final = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0], dtype=np.float32)
"""Per fingertip ``[fx, fy, fz, τx, τy, τz]`` sign flips under the reflection."""

_AXIS_MIRROR: Final = {"x+": "x-", "x-": "x+", "y+": "y+", "y-": "y-", "z+": "z-", "z-": "z+"}


def other_side(side: str) -> str:
    """``left`` ↔ ``right``."""
    if side not in emb.SIDES:
        raise ValueError(f"unknown side {side!r}; expected one of {list(emb.SIDES)}")
    return emb.SIDES[1 - emb.SIDES.index(side)]


def mirror_tactile(tactile: np.ndarray) -> np.ndarray:
    """One hand's ``[5 × 6]`` fingertip wrenches (flat, 30) as the other hand's sensors read the mirror scene."""
    t = np.asarray(tactile, dtype=np.float32).reshape(-1, 6)
    return (t * WRENCH_MIRROR).reshape(np.shape(tactile))


def mirror_axis(axis: str) -> str:
    """The rotation axis that is the mirror image of ``axis`` (unknown names, e.g. ``none``, map to themselves)."""
    return _AXIS_MIRROR.get(axis, axis)


def mirror_observation(obs: HandObservation) -> HandObservation:
    """``obs`` of one hand as the other hand would observe the mirror-image scene (joints unchanged)."""
    return dataclasses.replace(
        obs, side=other_side(obs.side), tactile=mirror_tactile(obs.tactile), axis=mirror_axis(obs.axis)
    )
