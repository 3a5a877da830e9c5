"""`dexmode teleop calibrate` and `record`: recordings, one-line errors, and a live device over WebSocket."""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from services.teleop_gateway.calibration import (
    load_for,
)
from services.teleop_gateway.readings import (
    Hello,
    Reading,
    decode_frame,
    encode_frame,
    hello_to_message,
    reading_to_message,
)
from tests.teleop_gateway.streams import PHASES, RATE_HZ, assert_matches, make_stream, make_truth, sample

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
