"""``charger_plugging``: the right hand grasps a charger from the table and plugs it into a power strip (DESIGN §11).

A prong's insertion depth is how far its tip is past the socket face along the insertion axis (``-y``) while
the tip is inside a slot's opening; the charger's depth is the shallower prong's. Success is that depth at least
:data:`INSERTED_M` now. Progress marks, each latched once seen: *grasped* (the charger touches the thumb and
another finger at once), *lifted* (grasped and its bottom :data:`LIFTED_M` above the table), *aligned* (both
tips on their slot lines within :data:`ALIGN_TOL` and at most :data:`ALIGN_NEAR` before the face, prongs within
:data:`ALIGN_ANGLE` of the axis), *inserted* (the success rule).

The expert (:class:`~sim.tasks.charger_expert.ChargerExpert`) drives the right arm by IK on the palm site and
the hand by a top-down pinch (:func:`sim.hand.charger_pinch`), through joint targets only, and inserts under a
force guard with a spiral search.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from services.common.tasks import CHARGER_INSERTED_M
from sim.objects import CHARGER
from sim.scenes.charger import INSERT_AXIS, insertion_depth, prong_tips, slot_offsets
from sim.scenes.tabletop import TABLE_TOP
from sim.simulator import SimState, Simulator
from sim.tasks import register_task
from sim.tasks.base import Expert, SimTask
from sim.tasks.charger_expert import ChargerExpert, ChargerExpertConfig
from sim.tasks.tabletop_pick import _finger_of_body

SCENE: Final = "charger"
MAX_STEPS: Final = 1500
"""Step limit at the 50 Hz control rate (30 s)."""
INSERTED_M: Final = CHARGER_INSERTED_M
"""Success: both prongs at least this deep in their slots, m (the registry's rule)."""
LIFTED_M: Final = 0.03
ALIGN_TOL: Final = 0.002
ALIGN_NEAR: Final = 0.02
ALIGN_ANGLE: Final = 0.1
"""The *aligned* mark's tolerances: m off the slot line, m before the face, rad off the axis."""
MARKS: Final = ("grasped", "lifted", "aligned", "inserted")
METRICS: Final = ("insertion_depth_m", "max_insertion_depth_m", *MARKS)
"""The depth now and the deepest seen (m), then each progress mark as 0 or 1."""


def aligned(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
    """Both tips on their slot lines, near the face and not past it, the prongs along the insertion axis."""
    off = slot_offsets(model, data)
    prong = data.xmat[model.body(CHARGER.name).id].reshape(3, 3)[:, 1] * -1.0
    on_line = bool((np.linalg.norm(off[:, [0, 2]], axis=1) <= ALIGN_TOL).all())
    near = bool(((off[:, 1] >= 0.0) & (off[:, 1] <= ALIGN_NEAR)).all())
    return on_line and near and float(prong @ INSERT_AXIS) >= np.cos(ALIGN_ANGLE)


@register_task
class ChargerPlugging(SimTask):
    """Plug the charger's two prongs into the strip's socket, right hand only.

    Args:
        sim: a simulator on the ``charger`` scene (default: a new one).
        expert_config: the expert's settings (default :class:`ChargerExpertConfig`).
    """

    name = "charger_plugging"
    hands = ("right",)

    def __init__(self, sim: Simulator | None = None, expert_config: ChargerExpertConfig | None = None) -> None:
        super().__init__(sim if sim is not None else Simulator(SCENE))
        self.expert_config = expert_config or ChargerExpertConfig()
        m = self.sim.model
        self._body = m.body(CHARGER.name).id
        self._fingers = _finger_of_body(m, "right")
        self.reset(0)

    def reset(self, seed: int) -> SimState:
        state = self.sim.reset(seed)
        self.marks = dict.fromkeys(MARKS, False)
        self.max_depth = 0.0
        return state

    def update(self) -> None:
        m, d = self.sim.model, self.sim.data
        depth = insertion_depth(m, d)
        self.max_depth = max(self.max_depth, depth)
        self.marks["grasped"] |= self._pinched()
        bottom = d.xpos[self._body, 2] - CHARGER.body_half[2] - TABLE_TOP
        self.marks["lifted"] |= self.marks["grasped"] and bottom >= LIFTED_M
        self.marks["aligned"] |= aligned(m, d)
        self.marks["inserted"] |= depth >= INSERTED_M

    def _pinched(self) -> bool:
        """Whether the charger touches the thumb and another finger of the right hand now."""
        d, m = self.sim.data, self.sim.model
        touching: set[str] = set()
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            for obj, other in ((b1, b2), (b2, b1)):
                if obj == self._body and other in self._fingers:
                    touching.add(self._fingers[other])
        return "thumb" in touching and len(touching) >= 2

    def success(self) -> bool:
        return insertion_depth(self.sim.model, self.sim.data) >= INSERTED_M

    def progress(self) -> float:
        return sum(self.marks.values()) / len(self.marks)

    def metrics(self) -> dict[str, float]:
        depth = insertion_depth(self.sim.model, self.sim.data)
        return {"insertion_depth_m": round(depth, 4), "max_insertion_depth_m": round(self.max_depth, 4)} | {
            k: float(v) for k, v in self.marks.items()
        }

    def expert(self, seed: int) -> Expert:
        """The scripted plugging (deterministic: ``seed`` only chose the scene)."""
        return ChargerExpert(self.sim, self.expert_config)


__all__ = ["MAX_STEPS", "METRICS", "SCENE", "ChargerPlugging", "aligned", "insertion_depth", "prong_tips"]
