"""The engaged hands (DESIGN §8): engage and release copilot links, feed them at the copilot's rate.

Owned by the loop and used only on its thread. Observations go out on the copilot's own clock
(robot time, so lockstep is deterministic), not on a divisor of the control rate.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from services.common import embodiment as emb
from services.common.types import HandObservation
from services.robot_gateway.backends.base import RobotState
from services.robot_gateway.copilot_link import CopilotLink, StreamFn
from services.robot_gateway.teleop import Pedals

OpenCopilot = Callable[[str, str, str], StreamFn]
"""(side, skill, axis) -> a function that opens a Control stream."""
Emit = Callable[..., None]


class CopilotHands:
    """One :class:`CopilotLink` per engaged hand.

    Args:
        open_copilot: stream opener; None: engaged hands hold.
        hz: copilot observation rate.
        stale_s: a copilot answer older than this is not used.
        emit: ``emit(kind, **fields)`` logs an event at the loop's step.
    """

    def __init__(self, open_copilot: OpenCopilot | None, hz: float, stale_s: float, emit: Emit) -> None:
        self._open, self.period, self.stale_s, self._emit = open_copilot, 1.0 / hz, stale_s, emit
        self._links: dict[str, CopilotLink] = {}
        self._next: dict[str, float] = {}

    @property
    def engaged(self) -> bool:
        return bool(self._links)

    def update(self, engaged: set[str], pedals: Pedals | None, skill: str, axis: str, trigger: float,
               state: RobotState, last_sent: np.ndarray, step: int) -> dict[str, np.ndarray | None]:  # fmt: skip
        """Engage/release to match ``engaged``; return side -> fresh ``[22]`` target (None: hold)."""
        for side in list(self._links):
            if side not in engaged:
                self.release(side)
        pressed: Mapping[str, bool] = pedals.pressed() if pedals is not None else {}
        for side in engaged - set(self._links):
            by_pedal = bool(pressed.get(side))
            sk, ax = (pedals.skill, pedals.axis) if by_pedal and pedals is not None else (skill, axis)
            self._engage(side, sk, ax, "pedal" if by_pedal else "trigger", trigger)
        targets: dict[str, np.ndarray | None] = {}
        for side in engaged:
            link = self._links.get(side)
            if link is not None:
                self._feed(link, state, last_sent, step)
                self._drain(link)
            targets[side] = link.target() if link is not None else None
        return targets

    def _engage(self, side: str, skill: str, axis: str, by: str, trigger: float) -> None:
        if self._open is None:
            return
        link = CopilotLink(side, self._open(side, skill, axis), skill, axis, self.stale_s)
        link.start()
        self._links[side] = link
        self._emit("copilot_engage", side=side, skill=skill, axis=axis, by=by, trigger=trigger)

    def _feed(self, link: CopilotLink, state: RobotState, last_sent: np.ndarray, step: int) -> None:
        due = self._next.get(link.side, -1.0)
        if state.time + 1e-9 < due and link.commands > 0:
            return
        sl = emb.hand_slice(link.side)  # type: ignore[arg-type]
        tactile = state.tactile[emb.tactile_slice(link.side)]  # type: ignore[arg-type]
        link.push(HandObservation(link.side, state.qpos[sl], last_sent[sl], tactile, link.skill, link.axis, step,
                                  state.time))  # fmt: skip
        base = due if due >= 0 else state.time  # keep the copilot's grid; re-anchor when far behind
        self._next[link.side] = max(base, state.time - self.period) + self.period

    def _drain(self, link: CopilotLink) -> None:
        while link.events:
            kind, fields = link.events.popleft()
            self._emit(kind, **fields)

    def release(self, side: str) -> None:
        """Close one hand's stream (its thread ends on its own; never wait on the network here)."""
        link = self._links.pop(side)
        self._next.pop(side, None)
        link.close(timeout=0.0)
        self._drain(link)
        self._emit("copilot_release", side=side, commands=link.commands)

    def release_all(self) -> None:
        for side in list(self._links):
            self.release(side)

    def snapshot(self) -> dict[str, Any]:
        """Engaged hands: skill, axis, whether the stream is up, commands received."""
        links = self._links.items()
        return {s: {"skill": k.skill, "axis": k.axis, "up": k.up, "commands": k.commands} for s, k in links}
