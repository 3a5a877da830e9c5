"""``apple_peeling``: the right hand peels a ring off the apple the left hand holds (DESIGN §11).

The peel is a ring of patches around the apple's upper part (:mod:`sim.tasks.peel_model`); a patch comes off
when the blade slides over it with a normal force inside the window. Progress is PCR, the peeled fraction
of the ring; success is the whole ring off. The expert (:class:`~sim.tasks.peel_expert.PeelExpert`) grasps
the peeler and alternates strokes with turns of the apple by the left hand, with the left pedal pressed.
"""

from __future__ import annotations

from typing import Final

from sim.objects import PEELER_BLADE
from sim.scenes import peeling as scene
from sim.simulator import SimState, Simulator
from sim.tasks import register_task
from sim.tasks.base import Expert, SimTask
from sim.tasks.peel_expert import PeelExpert, PeelExpertConfig
from sim.tasks.peel_model import PeelConfig, PeelRing, blade_contacts, pcr_25
from sim.tasks.rollout import substeps

SCENE: Final = "peeling"
MAX_STEPS: Final = 4000
"""Step limit at the 50 Hz control rate (80 s)."""
METRICS: Final = ("pcr", "pcr_25", "patches_peeled", "strokes", "rotations")
"""PCR exact and floored to 25 % steps, patches off, strokes made and rotation phases run by the expert."""


@register_task
class ApplePeeling(SimTask):
    """Peel a full ring off the apple: right hand with the peeler, left hand holding and turning the apple.

    Args:
        sim: a simulator on the ``peeling`` scene (default: a new one).
        peel: the ring and cutting window (default :class:`PeelConfig`).
        expert_config: the expert's settings (default :class:`PeelExpertConfig`).
        copilot_target: a copilot server the expert turns the apple through (None: the scripted turn).
    """

    name = "apple_peeling"
    hands = ("left", "right")
    calls_copilot = True

    def __init__(self, sim: Simulator | None = None, peel: PeelConfig | None = None,
                 expert_config: PeelExpertConfig | None = None, copilot_target: str | None = None) -> None:  # fmt: skip
        super().__init__(sim if sim is not None else Simulator(SCENE))
        self.ring = PeelRing(peel)
        self.expert_config = expert_config or PeelExpertConfig()
        self.copilot_target = copilot_target
        self._expert: PeelExpert | None = None
        self._blade = self.sim.model.geom(PEELER_BLADE).id
        self._apple = self.sim.model.body(scene.APPLE).id

    def reset(self, seed: int) -> SimState:
        self.ring.reset()
        self._expert = None
        return self.sim.reset(seed)

    def update(self) -> None:
        contacts = blade_contacts(self.sim.model, self.sim.data, self._blade, self._apple)
        self.ring.observe(contacts, substeps(self) * self.sim.timestep)

    def success(self) -> bool:
        return self.ring.complete()

    def progress(self) -> float:
        return self.ring.pcr()

    def metrics(self) -> dict[str, float]:
        e = self._expert
        return {
            "pcr": self.ring.pcr(),
            "pcr_25": pcr_25(self.ring.pcr()),
            "patches_peeled": float(self.ring.peeled.sum()),
            "strokes": float(e.strokes if e else 0),
            "rotations": float(e.rotations if e else 0),
        }

    def expert(self, seed: int) -> Expert:
        info = self.info
        self._expert = PeelExpert(self.sim, info.skill, info.axis, self.expert_config, self.copilot_target,
                                  lambda: self.ring.peeled)  # fmt: skip
        return self._expert


__all__ = ["MAX_STEPS", "METRICS", "SCENE", "ApplePeeling"]
