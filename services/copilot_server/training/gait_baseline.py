"""The open-loop baseline: a hand-designed periodic finger gait with a human operator's timing and amplitude noise.

Around the episode's grasp ``q0`` the four fingers sweep sideways (``mcp_aa``) in two antiphase pairs
(index + ring, middle + pinky) and press in (``mcp_fe`` + ``pip``) only on the stroke that pushes the object
the commanded way, lifting slightly on the return, so one pair always cages the object. ``z+`` (counter-
clockwise seen from above) strokes toward +y at the front of the ball, ``z−`` mirrors it. The thumb holds.

Human-like noise (per trial and per cycle): the period is drawn per trial (±20 %) and jitters per cycle
(±10 %), each finger's phase is offset (±0.4 rad), stroke amplitudes vary per cycle (±25 %), and a small
tremor (0.01 rad) rides on every joint. Parameters came from a coarse grid search on the nominal tennis ball
(sweep 0.1–0.3 rad, press 0.1–0.25 rad, 0.5–1 Hz): the gentlest stroke that kept the ball.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb

_IX = {s: i for i, s in enumerate(emb.HAND_JOINT_SUFFIXES)}
_FINGERS = ("index", "middle", "ring", "pinky")


@dataclass(frozen=True)
class GaitParams:
    sweep: float = 0.15
    """mcp_aa stroke amplitude, rad."""
    press: float = 0.25
    """extra mcp_fe + pip flexion on the driving stroke, rad."""
    lift: float = 0.3
    """fraction of ``press`` the fingers open on the return stroke."""
    hz: float = 0.5
    period_jitter_trial: float = 0.2
    period_jitter_cycle: float = 0.1
    phase_jitter: float = 0.4
    amp_jitter: float = 0.25
    tremor: float = 0.01


class FingerGait:
    """Joint targets ``[N, 22]`` of the gait for ``N`` trials, one control tick per :meth:`next`.

    Args:
        q0: ``[N, 22]`` the grasp each trial starts from.
        axis: ``z+`` or ``z-``; hold: play the grasp with tremor only.
        dt: control period, s.
    """

    def __init__(
        self,
        q0: np.ndarray,
        axis: str = "z+",
        hold: bool = False,
        seed: int = 0,
        dt: float = 0.05,
        p: GaitParams | None = None,
    ) -> None:
        self.q0, self.hold, self.dt, self.p = np.array(q0, dtype=float), hold, dt, p or GaitParams()
        self.n = self.q0.shape[0]
        self.sign = -1.0 if axis.endswith("-") else 1.0  # +mcp_aa moves a right-hand finger toward -y
        self.rng = np.random.default_rng(seed)
        self.hz = self.p.hz * (1 + self.rng.uniform(-self.p.period_jitter_trial, self.p.period_jitter_trial, self.n))
        self.finger_phase = self.rng.uniform(-self.p.phase_jitter, self.p.phase_jitter, (self.n, 4))
        self.phase = np.zeros(self.n)
        self.cycle = np.zeros(self.n, dtype=int)
        self._new_cycle(np.ones(self.n, dtype=bool))

    def _new_cycle(self, which: np.ndarray) -> None:
        k = int(which.sum())
        p = self.p
        if not hasattr(self, "rate"):
            self.rate, self.amp = np.zeros(self.n), np.ones(self.n)
        self.rate[which] = self.hz[which] * (1 + self.rng.uniform(-p.period_jitter_cycle, p.period_jitter_cycle, k))
        self.amp[which] = 1 + self.rng.uniform(-p.amp_jitter, p.amp_jitter, k)

    def next(self) -> np.ndarray:
        """Targets for this tick, then advance the phase."""
        p, q = self.p, self.q0.copy()
        if not self.hold:
            for j, f in enumerate(_FINGERS):
                ph = 2 * np.pi * self.phase + np.pi * (j % 2) + self.finger_phase[:, j]
                # sin(ph) falls while cos(ph) < 0: that stroke (-mcp_aa, toward +y) drives z+, so press then.
                drive = np.maximum(0.0, -np.cos(ph)) - p.lift * np.maximum(0.0, np.cos(ph))
                q[:, _IX[f"{f}_mcp_aa"]] += self.sign * self.amp * p.sweep * np.sin(ph)
                q[:, _IX[f"{f}_mcp_fe"]] += self.amp * p.press * drive
                q[:, _IX[f"{f}_pip"]] += self.amp * p.press * drive
        q += self.rng.normal(0.0, p.tremor, q.shape)
        self.phase += self.rate * self.dt
        wrapped = self.phase >= self.cycle + 1
        self.cycle[wrapped] += 1
        if wrapped.any():
            self._new_cycle(wrapped)
        return q
