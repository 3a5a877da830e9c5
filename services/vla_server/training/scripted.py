"""Scripted tabletop demonstrations: the ``tabletop_pick`` expert's episodes, recorded at the control rate.

The expert (``sim/tasks/tabletop_pick.py``) reaches above the object with the right palm facing down, descends,
closes the hand, lifts and holds. The IMCopilot trigger ``c`` is its right pedal, pressed from the moment the
hand closes, so at run time the copilot's skill keeps the grasp while the VLA moves the arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.common import embodiment as emb
from services.common.tasks import LIFT_SUCCESS_M
from sim.simulator import Simulator
from sim.tasks.base import joint_targets
from sim.tasks.tabletop_pick import OBJECT_WORDS, PickConfig, TabletopPick, object_pos


@dataclass
class Demo:
    """One recorded demonstration, ``T`` ticks at the control rate."""

    instruction: str
    target: str
    state: np.ndarray  # [T, 63]
    force: np.ndarray  # [T, 14]
    tactile: np.ndarray  # [T, 60]
    action: np.ndarray  # [T, 64] commanded targets + trigger
    images: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)  # tick -> camera -> [H, W, 3]
    lifted_m: float = 0.0

    @property
    def success(self) -> bool:
        return self.lifted_m > LIFT_SUCCESS_M


def record_demo(
    seed: int,
    seconds: float = 7.0,
    image_every: int = 5,
    image_size: int = 224,
    cfg: PickConfig | None = None,
    sim: Simulator | None = None,
) -> Demo:
    """Run the scripted pick in ``tabletop`` from ``seed`` for ``seconds`` and record every control tick."""
    task = TabletopPick(sim, cfg)
    sim = task.sim
    task.reset(seed)
    expert = task.expert(seed)
    hand = task.info.copilot_hand or task.side
    substeps = emb.PHYSICS_HZ // emb.CONTROL_HZ
    ticks = int(round(seconds * emb.CONTROL_HZ))
    z0 = object_pos(sim, expert.target)[2]
    q = np.array(sim.data.ctrl[: emb.STATE_DIM], dtype=np.float32)
    states, forces, tactiles, actions, images = [], [], [], [], {}
    for k in range(ticks):
        st = sim.state()
        cmd = expert.act(st, k)
        q = joint_targets(q, cmd)
        a = np.concatenate([q, [float(cmd.pedals.pressed()[hand])]]).astype(np.float32)
        states.append(st.qpos)
        forces.append(st.force)
        tactiles.append(st.tactile)
        actions.append(a)
        if k % image_every == 0:
            images[k] = sim.render(list(emb.VLA_CAMERAS), image_size, image_size)
        sim.step(a, substeps)
    return Demo(
        instruction=f"pick up the {OBJECT_WORDS[expert.target]}",
        target=expert.target,
        state=np.array(states, np.float32),
        force=np.array(forces, np.float32),
        tactile=np.array(tactiles, np.float32),
        action=np.array(actions, np.float32),
        images=images,
        lifted_m=float(object_pos(sim, expert.target)[2] - z0),
    )


__all__ = ["Demo", "record_demo"]
