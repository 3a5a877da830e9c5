"""Synthetic calibration streams with known answers, for the calibration and CLI tests.

Per arm joint an offset, sign and scale, per glove joint a min and max, a head neutral; with sensor noise and the
operator's transitions between poses inside the settle windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from services.common import embodiment as emb
from services.teleop_gateway.readings import (
    Reading,
    head_quaternion,
)
from services.teleop_gateway.solve import REFERENCE_ARM, Phases

PHASES = Phases(neutral_s=1.0, reference_s=1.0, range_s=2.0, settle_s=0.3)
RATE_HZ = 100.0
START = {"left": np.array([-0.3, 0.2, 0.1, -0.5, 0.0, 0.2, 0.1]), "right": np.array([0.1, -0.3, 0.2, -0.2, 0.4, 0, 0])}


@dataclass(frozen=True)
class Truth:
    """What a synthetic operator's devices really are."""

    offset: dict[str, np.ndarray]
    sign: dict[str, np.ndarray]
    scale: dict[str, np.ndarray]
    gmin: dict[str, np.ndarray]
    gmax: dict[str, np.ndarray]
    head_yaw: float = 0.2
    head_pitch: float = -0.1


def make_truth(seed: int = 0) -> Truth:
    rng = np.random.default_rng(seed)
    gmin = {s: rng.uniform(100, 300, emb.HAND_DOF) for s in emb.SIDES}
    return Truth(
        offset={s: rng.uniform(-1.0, 3.0, emb.ARM_DOF) for s in emb.SIDES},
        sign={s: rng.choice([-1.0, 1.0], emb.ARM_DOF) for s in emb.SIDES},
        scale={s: rng.uniform(0.5, 2.0, emb.ARM_DOF) for s in emb.SIDES},
        gmin=gmin,
        gmax={s: gmin[s] + rng.uniform(200, 800, emb.HAND_DOF) for s in emb.SIDES},
    )


def sample(truth: Truth, t: float, rng: np.random.Generator, seq: int, still: tuple = ()) -> Reading:
    """The reading at ``t`` s of an operator going through the phases (``still``: a joint that never moves)."""
    n, r, settle = PHASES.neutral_s, PHASES.reference_s, PHASES.settle_s
    arm, glove = {}, {}
    for side in emb.SIDES:
        ref = REFERENCE_ARM[side].copy()
        if still[:2] == ("arm", side):
            ref[still[2]] = 0.0
        # from where the operator was to 0, then to the reference pose and held
        q = max(0.0, 1.0 - t / (0.8 * settle)) * START[side] if t < n else min(1.0, (t - n) / (0.8 * settle)) * ref
        arm[side] = truth.offset[side] + q / (truth.sign[side] * truth.scale[side]) + rng.normal(0, 0.002, 7)
        u = np.full(emb.HAND_DOF, 0.3)
        if t >= n + r:  # open, fist, spread: every joint through its range, out of step
            u = 0.5 - 0.5 * np.cos(2 * math.pi * 1.5 * (t - n - r) + np.linspace(0, math.pi, emb.HAND_DOF))
        if still[:2] == ("glove", side):
            u[still[2]] = 0.3
        raw = truth.gmin[side] + u * (truth.gmax[side] - truth.gmin[side]) + rng.normal(0, 0.5, emb.HAND_DOF)
        glove[side] = raw
    if t < n:
        yaw, pitch = truth.head_yaw + rng.normal(0, 0.002), truth.head_pitch + rng.normal(0, 0.002)
    else:
        yaw, pitch = truth.head_yaw + 0.4 * math.sin(3 * t), truth.head_pitch + 0.2
    return Reading(seq=seq, t=100.0 + t, arm=arm, glove=glove, head=head_quaternion(yaw, pitch))


def make_stream(truth: Truth, seed: int = 1, still: tuple = (), seconds: float | None = None) -> list[Reading]:
    rng = np.random.default_rng(seed)
    times = np.arange(0.0, seconds or PHASES.total_s, 1.0 / RATE_HZ)
    return [sample(truth, float(t), rng, i, still) for i, t in enumerate(times)]


def assert_matches(cal_dict: dict, truth: Truth) -> None:
    for side in emb.SIDES:
        arm = cal_dict["arm"][side]
        assert np.allclose(arm["offset"], truth.offset[side], atol=2e-3), side
        assert np.array_equal(arm["sign"], truth.sign[side]), side
        assert np.allclose(arm["scale"], truth.scale[side], rtol=1e-2), side
        span = truth.gmax[side] - truth.gmin[side]
        assert np.allclose(cal_dict["glove"][side]["min"], truth.gmin[side], atol=0.01 * span + 2.0), side
        assert np.allclose(cal_dict["glove"][side]["max"], truth.gmax[side], atol=0.01 * span + 2.0), side
    assert cal_dict["head"]["yaw"] == pytest.approx(truth.head_yaw, abs=2e-3)
    assert cal_dict["head"]["pitch"] == pytest.approx(truth.head_pitch, abs=2e-3)
