"""Calibration: the maps and their inverses, the file, solving from a recorded stream, and the CLI on both inputs.

The streams are synthetic with known answers: per arm joint an offset, sign and scale, per glove joint a min and
max, a head neutral; with sensor noise and the operator's transitions between poses inside the settle windows.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.teleop_gateway.calibration import (
    IDENTITY,
    REFERENCE_ARM,
    ArmMap,
    Calibration,
    GloveMap,
    Phases,
    calibration_dir,
    calibration_path,
    load_for,
    mirror_arm,
    solve,
)
from services.teleop_gateway.readings import (
    Hello,
    Reading,
    decode_frame,
    encode_frame,
    head_quaternion,
    hello_to_message,
    reading_to_message,
)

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


# --- the CLI: recordings --------------------------------------------------------------------------------------


def _write(path: Path, stream: list[Reading], hello: bool = True) -> Path:
    frames = [encode_frame(hello_to_message(Hello("st", "bridge", "alice")))] if hello else []
    path.write_bytes(b"".join(frames + [encode_frame(reading_to_message(r)) for r in stream]))
    return path


def _phase_flags() -> list[str]:
    return ["--neutral-s", "1", "--reference-s", "1", "--range-s", "2", "--settle-s", "0.3"]


def _calibrate(*args: str):
    from dexmode.cli import app

    return CliRunner().invoke(app, ["teleop", "calibrate", "--operator", "alice", *_phase_flags(), *args])


def test_cli_calibrates_from_a_msgpack_recording(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEXMODE_DATA_DIR", str(tmp_path / "data"))
    truth = make_truth(5)
    rec = _write(tmp_path / "rec.msgpack", make_stream(truth))
    res = _calibrate("--recording", str(rec), "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    path = tmp_path / "data" / "teleop" / "calibration" / "alice.json"
    assert summary["path"] == str(path) and summary["readings"] == 400
    assert summary["solved"] == ["arm.left", "arm.right", "glove.left", "glove.right", "head"]
    assert_matches(json.loads(path.read_text()), truth)
    assert load_for("alice").source == str(path)


def test_cli_reads_json_lines_too(tmp_path: Path) -> None:
    truth = make_truth(6)
    rec = tmp_path / "rec.jsonl"
    rec.write_text("".join(json.dumps(reading_to_message(r)) + "\n" for r in make_stream(truth)))
    res = _calibrate("--recording", str(rec), "--out", str(tmp_path / "a.json"))
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith(f"wrote {tmp_path / 'a.json'}: arm.left, arm.right, glove.left")
    assert_matches(json.loads((tmp_path / "a.json").read_text()), truth)


def _truncated(tmp_path: Path) -> Path:
    rec = _write(tmp_path / "rec.msgpack", make_stream(make_truth(0)))
    rec.write_bytes(rec.read_bytes()[:-7])
    return rec


def _bad_frame(tmp_path: Path) -> Path:
    stream = make_stream(make_truth(0))
    msgs = [reading_to_message(r) for r in stream]
    msgs[10]["glove"]["left"] = msgs[10]["glove"]["left"][:21]
    (tmp_path / "rec.msgpack").write_bytes(b"".join(encode_frame(m) for m in msgs))
    return tmp_path / "rec.msgpack"


@pytest.mark.parametrize(
    ("make", "error"),
    [
        (_truncated, r"rec.msgpack: truncated after frame 400 \(byte \d+ of \d+\)"),
        (lambda p: _write(p / "rec.msgpack", []), "rec.msgpack: recording: no readings"),
        (lambda p: _write(p / "rec.msgpack", make_stream(make_truth(0), still=("arm", "right", 3))),
         r"rec.msgpack: arm.right\[3\] \(elbow\): did not move between the neutral and reference poses"),
        (_bad_frame, "rec.msgpack: frame 10: glove.left: expected 22 numbers, got 21"),
        (lambda p: p / "absent.msgpack", "absent.msgpack"),
    ],
)  # fmt: skip
def test_cli_errors_are_one_line(tmp_path: Path, make, error: str) -> None:
    res = _calibrate("--recording", str(make(tmp_path)), "--out", str(tmp_path / "a.json"))
    assert res.exit_code == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and re.match("error: .*" + error, lines[0]), res.stderr
    assert "Traceback" not in res.output and not (tmp_path / "a.json").exists()


def test_cli_wants_one_source(tmp_path: Path) -> None:
    res = _calibrate()
    assert res.exit_code == 1 and "error: give --recording FILE or --listen HOST:PORT" in res.stderr
    res = _calibrate("--recording", "x", "--listen", "127.0.0.1:0")
    assert res.exit_code == 1 and "one of them" in res.stderr
    res = _calibrate("--listen", "nowhere")
    assert res.exit_code == 1 and "error: --listen: expected HOST:PORT, got 'nowhere'" in res.stderr


# --- the CLI: live, a real device over WebSocket --------------------------------------------------------------


def _dexmode() -> str:
    return str(Path(sys.executable).parent / "dexmode")


def _listening_url(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], 0.2)
        if ready:
            line = proc.stderr.readline()
            if found := re.search(r"listening on (ws://\S+);", line):
                return found.group(1)
        assert proc.poll() is None, proc.stderr.read()
    raise AssertionError("the CLI never said where it listens")


def test_cli_live_calibrates_a_device_streaming_over_websocket(tmp_path: Path) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    truth, out = make_truth(7), tmp_path / "bob.json"
    cmd = [_dexmode(), "teleop", "calibrate", "--operator", "bob", "--listen", "127.0.0.1:0", "--out", str(out),
           "--wait-s", "30", *_phase_flags()]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        url = _listening_url(proc)
        with connect(url, open_timeout=10) as ws:
            ws.send(encode_frame(hello_to_message(Hello("st", "bridge", "bob"))))
            assert decode_frame(ws.recv(timeout=5))["type"] == "welcome"
            bad = reading_to_message(sample(truth, 0.0, np.random.default_rng(0), 0))
            bad["glove"]["left"] = bad["glove"]["left"][:21]
            ws.send(encode_frame(bad))
            error = decode_frame(ws.recv(timeout=5))
            assert (error["type"], error["code"], error["error"]) == (
                "error",
                400,
                "glove.left: expected 22 numbers, got 21",
            )
            rng, t0, seq = np.random.default_rng(1), time.monotonic(), 1
            try:
                while (t := time.monotonic() - t0) < PHASES.total_s + 5.0:  # until the CLI closes the connection
                    ws.send(encode_frame(reading_to_message(sample(truth, t, rng, seq))))
                    seq += 1
                    time.sleep(max(0.0, t0 + seq / RATE_HZ - time.monotonic()))
            except ConnectionClosed:
                pass
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert "NEUTRAL" in stderr and "REFERENCE" in stderr and "RANGE" in stderr
    assert stdout.startswith(f"wrote {out}: arm.left, arm.right, glove.left, glove.right, head")
    assert_matches(json.loads(out.read_text()), truth)


def test_cli_record_then_calibrate(tmp_path: Path) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    rec = tmp_path / "rec.msgpack"
    cmd = [_dexmode(), "teleop", "record", "--listen", "127.0.0.1:0", "--seconds", "0.5", "--out", str(rec)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with connect(_listening_url(proc), open_timeout=10) as ws:
            ws.send(encode_frame(hello_to_message(Hello("st", "exo"))))
            ws.recv(timeout=5)
            try:
                for seq in range(1000):
                    ws.send(encode_frame({"type": "reading", "seq": seq, "t": 0.01 * seq, "arm": {"left": [0.1] * 7}}))
                    time.sleep(0.01)
            except ConnectionClosed:
                pass
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    from services.teleop_gateway.calibrate_cli import read_recording

    readings = read_recording(rec)
    assert stdout.strip() == f"wrote {rec}: {len(readings)} readings" and 20 < len(readings) < 80
    assert [r.seq for r in readings] == list(range(len(readings)))
    assert all(0 <= r.t <= 0.6 for r in readings) and np.allclose(readings[0].arm["left"], 0.1)


def test_the_device_tap_speaks_the_protocol() -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from services.teleop_gateway.calibrate_cli import DeviceTap

    tap = DeviceTap("127.0.0.1", 0)
    tap.start()
    try:
        with pytest.raises(InvalidStatus, match="404"):
            connect(tap.url.replace("/v1/devices", "/v1/other"), open_timeout=5)
        with connect(tap.url, open_timeout=5) as ws, connect(tap.url, open_timeout=5) as twin:
            ws.send(encode_frame(hello_to_message(Hello("st", "exo"))))
            assert decode_frame(ws.recv(timeout=5))["type"] == "welcome"
            twin.send(encode_frame(hello_to_message(Hello("st", "exo"))))
            assert decode_frame(twin.recv(timeout=5))["code"] == 409
            ws.send("not binary")
            assert "text frames are refused" in decode_frame(ws.recv(timeout=5))["error"]
            ws.send(encode_frame({"type": "reading", "seq": 5, "t": 0.0}))  # before begin(): checked, not kept
            assert tap.wait_for(1, 5.0) and not tap.readings
            tap.begin()
            ws.send(encode_frame({"type": "reading", "seq": 5, "t": 0.0}))
            assert decode_frame(ws.recv(timeout=5)) == {
                "type": "error", "seq": 5, "code": 400, "error": "seq: 5 is not above the device's last 5"
            }  # fmt: skip
            ws.send(encode_frame({"type": "reading", "seq": 6, "t": 123.0, "head": [1.0, 0.0, 0.0, 0.0]}))
            deadline = time.monotonic() + 5
            while not tap.readings and time.monotonic() < deadline:
                time.sleep(0.01)
        assert len(tap.readings) == 1 and tap.readings[0].seq == 0 and 0 <= tap.readings[0].t < 5.0
    finally:
        tap.close()
