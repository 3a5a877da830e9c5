"""The vibrotactile curve by hand, its checks, and the feedback overlays."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.teleop import Feedback
from services.teleop_gateway.haptics import Overlay, VibroCurve, overlay


def _wrench(forces: dict[int, tuple[float, float, float]], torque: float = 0.0) -> np.ndarray:
    """``[60]`` fingertip wrenches: the given forces per fingertip index, and ``torque`` on every torque axis."""
    w = np.zeros((len(emb.FINGERTIPS), len(emb.WRENCH_AXES)))
    w[:, 3:] = torque
    for tip, f in forces.items():
        w[tip, :3] = f
    return w.reshape(-1)


def test_intensity_by_hand() -> None:
    curve = VibroCurve()  # f0 0.5 N, f1 10 N, gamma 0.6
    w = _wrench({0: (0.3, 0.0, 0.4), 1: (3.0, 0.0, 4.0), 2: (0.0, 0.0, -12.0), 9: (0.0, 5.25, 0.0)}, torque=50.0)
    vibro = curve.intensities(w)
    assert vibro.dtype == np.float32 and vibro.shape == (10,)
    assert vibro[0] == 0.0  # |f| = 0.5 N: at f0, not above
    assert vibro[1] == pytest.approx(((5.0 - 0.5) / 9.5) ** 0.6)
    assert vibro[2] == 1.0  # beyond f1: saturated
    assert vibro[9] == pytest.approx(0.5**0.6)
    assert np.all(vibro[3:9] == 0.0)  # the torques (50 N·m) do not count
    assert curve.contacts(w).tolist() == [False, True, True] + [False] * 6 + [True]
    assert curve.forces(w)[[0, 1, 2]] == pytest.approx([0.5, 5.0, 12.0])


def test_the_curve_is_configurable() -> None:
    linear = VibroCurve(f0_n=0.0, f1_n=2.0, gamma=1.0)
    assert linear.intensities(_wrench({4: (1.0, 0.0, 0.0)}))[4] == pytest.approx(0.5)
    assert linear.contacts(_wrench({4: (1e-3, 0.0, 0.0)}))[4]


@given(st.lists(st.floats(0.0, 50.0), min_size=10, max_size=10))
def test_intensities_lie_in_0_1_and_rise_with_force(norms: list[float]) -> None:
    curve = VibroCurve()
    w = _wrench({i: (0.0, 0.0, f) for i, f in enumerate(norms)})
    vibro = curve.intensities(w)
    assert np.all((vibro >= 0) & (vibro <= 1))
    order = np.argsort(norms, kind="stable")
    assert np.all(np.diff(vibro[order]) >= 0)


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"f0_n": 10.0, "f1_n": 10.0}, r"vibro.f1_n: expected above f0_n \(10.0 N\)"),
        ({"f0_n": 5.0, "f1_n": 1.0}, "vibro.f1_n: expected above f0_n"),
        ({"gamma": 0.0}, "vibro.gamma: expected above 0"),
        ({"f0_n": -0.1}, "vibro.f0_n: expected 0 N or more"),
        ({"f1_n": math.inf}, "vibro.f1_n: expected a finite number"),
    ],
)
def test_a_bad_curve_is_refused(kwargs: dict, error: str) -> None:
    with pytest.raises(ValidationError, match=error):
        VibroCurve(**kwargs)


def test_a_wrench_of_the_wrong_length_is_refused() -> None:
    with pytest.raises(ValidationError, match=r"wrench: expected shape \[60\], got \[30\]"):
        VibroCurve().intensities(np.zeros(30))


def test_overlay_of_a_feedback() -> None:
    fb = Feedback(step=3, timestamp=0.06, state=np.zeros(emb.STATE_DIM), force=np.arange(14.0),
                  tactile=_wrench({5: (0.0, 2.0, 0.0)}), hand_sources=("teleop", "copilot"), acked_seq=1,
                  estop=False)  # fmt: skip
    ov = overlay(fb, VibroCurve(f0_n=1.0, f1_n=3.0, gamma=1.0))
    assert isinstance(ov, Overlay)
    assert ov.torque.dtype == np.float32 and ov.torque.tolist() == list(range(14))
    assert ov.contacts.tolist() == [i == 5 for i in range(10)]
    assert ov.vibro[5] == pytest.approx(0.5)
    msg = ov.to_message()
    assert set(msg) == {"torque", "wrench", "contacts", "vibro"}
    assert len(msg["wrench"]) == emb.TACTILE_DIM and msg["contacts"][5] is True and isinstance(msg["vibro"][0], float)
    assert overlay(fb).contacts.tolist() == fb.contacts()  # the default curve's f0 is the contract's threshold
