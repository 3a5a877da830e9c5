"""Who commands what on a tick (DESIGN §8): hand sources, and the composed ``[63]`` command.

Pure functions over the tick's inputs; the loop owns the state (engagement, freshness).

Modes:
    autonomous: arms, body and hands from the VLA; the configured hand goes to the copilot while
        the chunk's trigger ``c > 0.5``.
    teleop: everything from the operator; a pressed pedal hands that hand to the copilot.
    shared: arms and body from the VLA, hands from the operator (pedals -> copilot), and the VLA
        trigger can still engage the configured hand.
Anything missing (no chunk, stale teleop, copilot down) is ``hold``: the last command sent.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets

MODES = ("autonomous", "teleop", "shared")
TRIGGER_THRESHOLD = 0.5


@dataclass(frozen=True)
class Composed:
    """The composed command before safety, and who produced each part."""

    target: np.ndarray  # [63]
    hand_sources: tuple[str, str]  # left, right
    arm_source: str


class TriggerLatch:
    """The copilot trigger with a release debounce: ``c > 0.5`` engages at once (the paper's rule); the
    hand goes back to the VLA only after ``release_ticks`` ticks in a row with ``c <= 0.5``, so a sampled
    ``c`` hovering near 0.5 does not hand the fingers back and forth every tick. Without a VLA action
    this tick the decision is kept. ``release_ticks = 1`` is the bare threshold."""

    def __init__(self, release_ticks: int = 1) -> None:
        if release_ticks < 1:
            raise ValueError(f"release_ticks must be >= 1, got {release_ticks}")
        self.release_ticks = release_ticks
        self.on = False
        self._low = 0

    def update(self, trigger: float | None) -> bool:
        if trigger is None:
            return self.on
        if trigger > TRIGGER_THRESHOLD:
            self.on, self._low = True, 0
        elif self.on:
            self._low += 1
            if self._low >= self.release_ticks:
                self.on, self._low = False, 0
        return self.on


def trigger_on(trigger: float | None, was_on: bool) -> bool:
    """``c > 0.5``; without a VLA action this tick the previous decision is kept (latched)."""
    return was_on if trigger is None else bool(trigger > TRIGGER_THRESHOLD)


def engaged_hands(mode: str, triggered: bool, copilot_hand: str | None, pedals: Mapping[str, bool]) -> set[str]:
    """Hands that go to the copilot this tick.

    Args:
        mode: one of :data:`MODES`.
        triggered: the VLA trigger is on (see :func:`trigger_on`).
        copilot_hand: the hand the task configures for the trigger (None: the trigger is ignored).
        pedals: pedal state per side (teleop/shared only).
    """
    hands: set[str] = set()
    if mode in ("autonomous", "shared") and copilot_hand and triggered:
        hands.add(copilot_hand)
    if mode in ("teleop", "shared"):
        hands |= {s for s in emb.SIDES if pedals.get(s)}
    return hands


def compose(
    mode: str,
    hold: np.ndarray,
    vla: np.ndarray | None,
    teleop: TeleopTargets | None,
    copilot: Mapping[str, np.ndarray | None],
) -> Composed:
    """Compose the ``[63]`` command.

    Args:
        mode: one of :data:`MODES`.
        hold: ``[63]`` the last command sent (the hold target).
        vla: ``[64]`` this tick's VLA action, or None.
        teleop: the operator's fresh targets, or None when stale or absent.
        copilot: engaged side -> ``[22]`` fresh copilot target, or None when the copilot is down.
    """
    target = np.array(hold, dtype=np.float32, copy=True)
    arm_src = "hold"
    if mode in ("autonomous", "shared") and vla is not None:
        target[emb.ARM], target[emb.BODY] = vla[emb.ARM], vla[emb.BODY]
        arm_src = "vla"
    elif mode == "teleop" and teleop is not None:
        if teleop.arm is not None:
            target[emb.ARM] = teleop.arm
        if teleop.body is not None:
            target[emb.BODY] = teleop.body
        arm_src = "teleop"
    sources = []
    for side in emb.SIDES:
        sl = emb.hand_slice(side)
        src = "hold"
        if side in copilot:
            cop = copilot[side]
            if cop is not None:
                target[sl], src = cop, "copilot"
        elif mode == "autonomous" and vla is not None:
            target[sl], src = vla[sl], "vla"
        elif mode in ("teleop", "shared") and teleop is not None and teleop.hand is not None:
            target[sl], src = teleop.hand[sl.start - emb.HAND.start : sl.stop - emb.HAND.start], "teleop"
        sources.append(src)
    return Composed(target, (sources[0], sources[1]), arm_src)
