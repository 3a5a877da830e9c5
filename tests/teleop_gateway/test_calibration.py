"""Calibration: the maps and their inverses, the file, and solving from a recorded stream (streams.py)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.teleop_gateway.calibration import (
    IDENTITY,
    ArmMap,
    Calibration,
    GloveMap,
    calibration_dir,
    calibration_path,
    load_for,
)
from services.teleop_gateway.readings import (
    Reading,
    head_quaternion,
)
from services.teleop_gateway.solve import REFERENCE_ARM, Phases, mirror_arm, solve
from tests.teleop_gateway.streams import PHASES, assert_matches, make_stream, make_truth

# --- the maps -------------------------------------------------------------------------------------------------


def test_the_identity_passes_readings_through() -> None:
    cal = Calibration.identity("alice")
    raw = np.linspace(-1, 1, 7)
    assert np.array_equal(cal.arm_to_robot("left", raw), raw) and np.array_equal(cal.arm_to_device("right", raw), raw)
    u = np.linspace(-0.5, 1.5, 22)
    assert np.array_equal(cal.glove_to_unit("left", u), np.clip(u, 0, 1))
    assert (cal.head_yaw, cal.head_pitch, cal.filter_hz, cal.source) == (0.0, 0.0, 0.0, IDENTITY)


def test_the_maps_by_hand() -> None:
    m = ArmMap(offset=[1.0] * 7, sign=[-1.0] + [1.0] * 6, scale=[2.0] * 7)
    assert m.to_robot(np.full(7, 1.5))[:2].tolist() == [-1.0, 1.0]  # q = sign * scale * (raw - offset)
    g = GloveMap(min=[100.0] * 22, max=[300.0] * 22)
    assert g.to_unit(np.array([150.0] + [400.0] * 21))[:2].tolist() == [0.25, 1.0]
    reversed_sensor = GloveMap(min=[300.0] * 22, max=[100.0] * 22)  # reads less as the finger closes
    assert reversed_sensor.to_unit(np.full(22, 250.0))[0] == 0.25


@given(
    st.lists(st.floats(-100, 100), min_size=7, max_size=7),
    st.lists(st.sampled_from([-1.0, 1.0]), min_size=7, max_size=7),
    st.lists(st.floats(1e-2, 1e2), min_size=7, max_size=7),
    st.lists(st.floats(-5, 5), min_size=7, max_size=7),
)
def test_arm_to_device_inverts_arm_to_robot(offset: list, sign: list, scale: list, q: list) -> None:
    m = ArmMap(offset, sign, scale)
    assert np.allclose(m.to_robot(m.to_device(np.array(q))), q, atol=1e-9)


@given(st.lists(st.floats(-1e3, 1e3), min_size=22, max_size=22), st.floats(1.0, 1e3), st.floats(0.0, 1.0))
def test_unit_to_glove_inverts_glove_to_unit(lo: list, width: float, u: float) -> None:
    g = GloveMap(lo, np.array(lo) + width)
    assert np.allclose(g.to_unit(g.to_device(np.full(22, u))), u, atol=1e-9)


@pytest.mark.parametrize(
    ("build", "error"),
    [
        (lambda: ArmMap([0.0] * 7, [1.0] * 6 + [0.5], [1.0] * 7), r"sign\[6\]: expected \+1 or -1"),
        (lambda: ArmMap([0.0] * 7, [1.0] * 7, [1.0, 0.0] + [1.0] * 5), r"scale\[1\]: expected a number above 0"),
        (lambda: ArmMap([0.0] * 6, [1.0] * 7, [1.0] * 7), "offset: expected 7 numbers, got 6"),
        (lambda: ArmMap([math.nan] * 7, [1.0] * 7, [1.0] * 7), r"offset\[0\]: expected a finite number"),
        (lambda: GloveMap([0.0] * 22, [1.0] * 21 + [0.0]), r"max\[21\]: equals min"),
        (lambda: Calibration("a", {"left": ArmMap.identity()}, {}), "arm: expected the sides left and right"),
    ],
)
def test_a_bad_map_is_a_validation_error(build, error: str) -> None:
    with pytest.raises(ValidationError, match=error):
        build()


def test_the_right_reference_arm_mirrors_the_left() -> None:
    left, right = REFERENCE_ARM["left"], REFERENCE_ARM["right"]
    assert np.all(left != 0)  # every joint moves between the neutral and the reference pose
    flipped = [emb.ARM_JOINT_SUFFIXES[i] for i in np.flatnonzero(np.sign(left) != np.sign(right))]
    assert flipped == ["shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll"]
    assert np.array_equal(mirror_arm(right), left)


# --- the file -------------------------------------------------------------------------------------------------


def _solved(seed: int = 0) -> Calibration:
    return solve(make_stream(make_truth(seed)), PHASES, operator="alice", created="2026-01-01T00:00:00+00:00")


def test_save_load_round_trip(tmp_path: Path) -> None:
    cal = _solved()
    path = cal.save(tmp_path / "deep" / "alice.json")
    back = Calibration.load(path)
    assert back.to_dict() == cal.to_dict() and back.source == str(path)
    assert json.loads(path.read_text())["version"] == 1
    assert not [p for p in path.parent.iterdir() if p.name != "alice.json"]  # no temporary left behind


def test_the_calibration_directory_is_under_the_data_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("DEXMODE_DATA_DIR", str(tmp_path))
    assert calibration_dir() == tmp_path / "teleop" / "calibration"
    assert calibration_path("alice") == tmp_path / "teleop" / "calibration" / "alice.json"
    with pytest.raises(ValidationError, match="operator: '../alice' is not a valid name"):
        calibration_path("../alice")


def test_load_for_falls_back_to_the_identity_only_without_a_file(tmp_path: Path) -> None:
    missing = load_for("bob", tmp_path)
    assert missing.source == IDENTITY and missing.operator == "bob"
    assert load_for("", tmp_path).source == IDENTITY
    _solved().save(tmp_path / "alice.json")
    found = load_for("alice", tmp_path)
    assert found.source == str(tmp_path / "alice.json") and found.filter_hz == 8.0
    (tmp_path / "carol.json").write_text("{")
    with pytest.raises(ValidationError, match="carol.json: not JSON"):
        load_for("carol", tmp_path)


def _edit(d: dict, dotted: str, value: object) -> dict:
    *head, last = dotted.split(".")
    node = d
    for key in head:
        node = node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return d


_DELETE = object()


@pytest.mark.parametrize(
    ("field", "value", "error"),
    [
        ("arm.left.scale", [1.0] * 6, "arm.left.scale: expected 7 numbers, got 6"),
        ("arm.right.sign", [1.0] * 6 + [0.0], r"arm.right.sign\[6\]: expected \+1 or -1"),
        ("glove.left.max", "wide", "glove.left.max: expected 22 numbers, got str"),
        ("glove.right.min", _DELETE, "glove.right.min: missing"),
        ("head.yaw", None, "head.yaw: expected a finite number, got None"),
        ("head", _DELETE, "head: missing"),
        ("version", 2, "version: expected 1, got 2"),
        ("filter_hz", -1.0, "filter_hz: expected 0 .off. or above"),
        ("arm.middle", {}, "arm.middle: unknown field"),
        ("extra", 1, "extra: unknown field"),
    ],
)
def test_a_bad_file_is_one_line_naming_the_path_and_the_field(
    tmp_path: Path, field: str, value: object, error: str
) -> None:
    path = tmp_path / "alice.json"
    path.write_text(json.dumps(_edit(_solved().to_dict(), field, value)))
    with pytest.raises(ValidationError) as info:
        Calibration.load(path)
    assert re.match(re.escape(str(path)) + ": " + error, str(info.value)), str(info.value)
    assert "\n" not in str(info.value)


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match=f"^{re.escape(str(tmp_path / 'x.json'))}: no such calibration file$"):
        Calibration.load(tmp_path / "x.json")


# --- solving --------------------------------------------------------------------------------------------------


def test_solve_finds_the_known_answers() -> None:
    truth = make_truth(0)
    cal = solve(make_stream(truth), PHASES, operator="alice", filter_hz=5.0)
    assert_matches(cal.to_dict(), truth)
    assert (cal.operator, cal.filter_hz) == ("alice", 5.0) and cal.created.endswith("+00:00")


def test_the_solved_maps_put_the_poses_where_the_robot_has_them() -> None:
    truth = make_truth(3)
    cal = solve(make_stream(truth), PHASES)
    for side in emb.SIDES:
        ref_raw = truth.offset[side] + REFERENCE_ARM[side] / (truth.sign[side] * truth.scale[side])
        assert np.allclose(cal.arm_to_robot(side, ref_raw), REFERENCE_ARM[side], atol=1e-2)
        assert np.allclose(cal.glove_to_unit(side, truth.gmax[side]), 1.0, atol=0.02)


def test_a_side_never_streamed_keeps_the_identity() -> None:
    stream = [Reading(r.seq, r.t, glove={"left": r.glove["left"]}) for r in make_stream(make_truth(0))]
    cal = solve(stream, PHASES)
    assert np.array_equal(cal.arm["left"].scale, np.ones(7)) and np.array_equal(cal.arm["right"].offset, np.zeros(7))
    assert np.array_equal(cal.glove["right"].max, np.ones(22)) and not np.array_equal(
        cal.glove["left"].max, np.ones(22)
    )
    assert (cal.head_yaw, cal.head_pitch) == (0.0, 0.0)


def test_the_head_neutral_near_half_a_turn_does_not_split() -> None:
    stream = [Reading(i, 0.01 * i, head=head_quaternion(math.pi - 0.001 if i % 2 else -math.pi + 0.001, 0.0))
              for i in range(150)]  # fmt: skip
    cal = solve(stream, Phases(neutral_s=1.0, reference_s=0.1, range_s=0.1, settle_s=0.0))
    assert abs(cal.head_yaw) == pytest.approx(math.pi, abs=2e-3)


@pytest.mark.parametrize(
    ("stream", "error"),
    [
        ([], "recording: no readings"),
        ([Reading(0, 0.0), Reading(1, 0.1)], "recording: no arm, glove or head readings to calibrate"),
        (make_stream(make_truth(0), seconds=1.2), r"arm.left: no readings in the reference window \(1.3-2 s\)"),
        (
            make_stream(make_truth(0), still=("arm", "left", 3)),
            r"arm.left\[3\] \(elbow\): did not move between the neutral and reference poses",
        ),
        (
            make_stream(make_truth(0), still=("glove", "right", 5)),
            r"glove.right\[5\] \(index_mcp_fe\): did not move over the range",
        ),
    ],
)
def test_solve_refuses_a_stream_it_cannot_calibrate_from(stream: list, error: str) -> None:
    with pytest.raises(ValidationError, match="^" + error):
        solve(stream, PHASES)


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"settle_s": -1.0}, "settle_s: expected 0 or more seconds"),
        ({"neutral_s": 1.0, "settle_s": 1.0}, r"neutral_s: expected more than settle_s \(1.0 s\)"),
        ({"range_s": math.inf}, "range_s: expected more than settle_s"),
    ],
)
def test_bad_phases_are_refused(kwargs: dict, error: str) -> None:
    with pytest.raises(ValidationError, match=error):
        Phases(**kwargs)
