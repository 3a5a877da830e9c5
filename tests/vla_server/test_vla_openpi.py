"""The openpi-compatible websocket: wire format, key mapping, errors, /healthz, Api-Key; the real openpi-client."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from services.common import embodiment as emb
from services.common.errors import DecodeError, ValidationError
from services.common.names import UnknownNameError
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import VlaEngine
from services.vla_server.openpi import KEYMAPS, OpenpiKeyMap, get_keymap, packb, unpackb
from services.vla_server.server import ServerThread
from tests.vla_server.conftest import make_engine, make_server


def aloha_obs(seed: int = 0, chw: bool = True) -> dict[str, Any]:
    """An observation the way an openpi ALOHA-style client sends it (CHW uint8 frames, nested images)."""
    obs = synthetic_observation(seed)
    frames = {k: (v.transpose(2, 0, 1) if chw else v) for k, v in obs.images.items()}
    return {
        "images": {
            "cam_high": frames["head_left"],
            "cam_left_wrist": frames["wrist_left"],
            "cam_right_wrist": frames["wrist_right"],
        },
        "state": obs.state,
        "force": obs.force,
        "tactile": obs.tactile,
        "prompt": obs.prompt,
        "seed": seed,
    }


def ws_url(server: ServerThread) -> str:
    assert server.server.openpi is not None
    return f"ws://127.0.0.1:{server.server.openpi.port}"


def test_msgpack_numpy_round_trip_and_rejects_bad_arrays() -> None:
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.int64(7), "t": "x", "n": [1, 2]}
    out = unpackb(packb(msg))
    np.testing.assert_array_equal(out["a"], msg["a"])
    assert out["a"].dtype == np.float32 and out["s"] == 7 and out["t"] == "x"
    with pytest.raises(TypeError):
        packb({"o": np.array([object()])})
    bad = packb({"a": np.zeros(3, np.float32)}).replace(b"<f4", b"|O8")
    with pytest.raises(DecodeError):
        unpackb(bad)
    with pytest.raises(DecodeError):
        unpackb(b"\xc1garbage")


def test_round_trip_matches_grpc_engine(server: ServerThread, engine: VlaEngine) -> None:
    with connect(ws_url(server), compression=None, max_size=None) as ws:
        metadata = unpackb(ws.recv())
        assert metadata["action_horizon"] == 50 and metadata["action_dim"] == 64
        assert metadata["keymap"]["name"] == "aloha"
        for seed in (3, 4):
            ws.send(packb(aloha_obs(seed)))
            reply = unpackb(ws.recv())
            assert reply["actions"].shape == (50, 64) and reply["actions"].dtype == np.float32
            assert {"infer_ms", "queue_ms", "total_ms", "batch_size"} <= set(reply["server_timing"])
            expected = engine.infer_blocking(synthetic_observation(seed), seed=seed).actions
            np.testing.assert_array_equal(reply["actions"], expected)
        assert "prev_total_ms" in reply["server_timing"]


def test_episode_control_messages_are_acknowledged_between_observations(server: ServerThread) -> None:
    """Newer openpi clients send ``__ctrl__`` frames (``episode_start``/``episode_end``); they are no observations."""
    with connect(ws_url(server), compression=None, max_size=None) as ws:
        ws.recv()
        start = {"__ctrl__": "episode_start", "__experiment__": "x", "__task__": "t", "__episode_id__": 3}
        ws.send(packb(start))
        assert unpackb(ws.recv()) == {"__ctrl__": "episode_start", "ok": True}
        ws.send(packb(aloha_obs(1)))
        assert unpackb(ws.recv())["actions"].shape == (50, 64)
        ws.send(packb({"__ctrl__": "episode_end", "__success__": True}))
        assert unpackb(ws.recv())["ok"] is True
        ws.send(packb({"__ctrl__": "reboot"}))
        text = ws.recv()
        assert isinstance(text, str) and "__ctrl__" in text and "episode_start" in text


def test_bad_observation_sends_text_then_closes(server: ServerThread) -> None:
    obs = aloha_obs(0)
    obs["state"] = np.zeros(10, np.float32)
    with connect(ws_url(server), compression=None) as ws:
        ws.recv()
        ws.send(packb(obs))
        text = ws.recv()
        assert isinstance(text, str) and "state" in text and "shape" in text
        with pytest.raises(ConnectionClosed) as info:
            ws.recv()
        assert info.value.rcvd is not None and info.value.rcvd.code == 1008


def test_text_frame_is_rejected(server: ServerThread) -> None:
    with connect(ws_url(server)) as ws:
        ws.recv()
        ws.send("hello")
        assert "binary" in ws.recv()


def test_healthz(server: ServerThread) -> None:
    with urllib.request.urlopen(ws_url(server).replace("ws://", "http://") + "/healthz", timeout=5) as resp:
        assert resp.status == 200 and resp.read() == b"OK\n"


def test_api_key_auth() -> None:
    srv = make_server(make_engine(), openpi_port=0, token="k3y")
    try:
        with pytest.raises(InvalidStatus) as info:
            connect(ws_url(srv))
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            connect(ws_url(srv), additional_headers={"Authorization": "Api-Key nope"})
        for headers in ({"Authorization": "Api-Key k3y"}, {"Api-Key": "k3y"}):
            with connect(ws_url(srv), additional_headers=headers) as ws:
                ws.recv()
                ws.send(packb(aloha_obs(1)))
                assert unpackb(ws.recv())["actions"].shape == (50, 64)
        with urllib.request.urlopen(ws_url(srv).replace("ws://", "http://") + "/healthz", timeout=5) as resp:
            assert resp.status == 200  # the probe needs no key
    finally:
        srv.stop()


def test_keymaps_map_to_the_embodiment() -> None:
    obs, seed, steps = KEYMAPS["aloha"].observation(aloha_obs(2, chw=False))
    ref = synthetic_observation(2)
    assert seed == 2 and steps == 0
    for cam in emb.VLA_CAMERAS:
        np.testing.assert_array_equal(obs.images[cam], ref.images[cam])
    flat = {f"observation/images/{c}": ref.images[c] for c in emb.VLA_CAMERAS}
    flat |= {"observation/state": ref.state, "prompt": "go"}
    obs, seed, _ = KEYMAPS["dexmode"].observation(flat)
    assert seed is None and not obs.force.any() and not obs.tactile.any()  # absent sensors → zeros
    strict = OpenpiKeyMap(**{**KEYMAPS["dexmode"].to_dict(), "missing_sensors": "error"})
    with pytest.raises(ValidationError, match="observation/force"):
        strict.observation(flat)
    with pytest.raises(ValidationError, match="images/cam_high"):
        KEYMAPS["aloha"].observation({"state": ref.state, "prompt": "go"})
    with pytest.raises(UnknownNameError, match="did you mean 'aloha'"):
        get_keymap("alhoa")


def test_keymap_from_json(tmp_path: Path) -> None:
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"images": {"head_left": "a", "wrist_left": "b", "wrist_right": "c"}, "state": "q"}))
    km = get_keymap(str(path))
    assert km.name == "mine" and km.state == "q" and km.images["wrist_left"] == "b"


# --- the real openpi-client from PyPI, in its own environment (it pins numpy < 2) -------------

OPENPI_VENV = Path(os.environ.get("DEXMODE_OPENPI_VENV", Path.home() / ".cache" / "dexmode" / "openpi-client-venv"))

PEER_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy

    port, key = int(sys.argv[1]), sys.argv[2]
    rng = np.random.default_rng(0)
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
    meta = policy.get_server_metadata()
    img = lambda: rng.integers(0, 256, (3, 224, 224), dtype=np.uint8)
    obs = {
        "images": {"cam_high": img(), "cam_left_wrist": img(), "cam_right_wrist": img()},
        "state": np.zeros(63, np.float32), "force": np.zeros(14, np.float32), "tactile": np.zeros(60, np.float32),
        "prompt": "fold the towel", "seed": 7,
    }
    out = policy.infer(obs)
    again = policy.infer(obs)
    obs["state"] = np.zeros(5, np.float32)
    try:
        policy.infer(obs)
        error = None
    except RuntimeError as exc:
        error = str(exc)
    print(json.dumps({
        "numpy": np.__version__, "horizon": meta["action_horizon"], "shape": list(out["actions"].shape),
        "dtype": str(out["actions"].dtype), "timing": sorted(out["server_timing"]),
        "repeatable": bool(np.array_equal(out["actions"], again["actions"])),
        "first_row": out["actions"][0].tolist(), "error": error,
    }))
    """
)


def _openpi_python() -> Path:
    py = OPENPI_VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(OPENPI_VENV)], check=True)
        subprocess.run(
            [str(py), "-m", "pip", "install", "-q", "openpi-client", "typing_extensions"], check=True, timeout=600
        )
    return py


@pytest.mark.peer
def test_real_openpi_client_round_trip(tmp_path: Path) -> None:
    py = _openpi_python()
    engine = make_engine()
    srv = make_server(engine, openpi_port=0, token="peer-key")
    try:
        script = tmp_path / "peer.py"
        script.write_text(PEER_SCRIPT)
        assert srv.server.openpi is not None
        run = subprocess.run(
            [str(py), str(script), str(srv.server.openpi.port), "peer-key"],
            capture_output=True,
            text=True,
            timeout=120,
            env={"PATH": os.environ.get("PATH", "")},
        )
        assert run.returncode == 0, run.stderr
        out = json.loads(run.stdout.strip().splitlines()[-1])
    finally:
        srv.stop()
    assert out["numpy"].startswith("1.")  # a genuinely separate environment
    assert out["horizon"] == 50 and out["shape"] == [50, 64] and out["dtype"] == "float32"
    assert {"infer_ms", "queue_ms", "total_ms"} <= set(out["timing"]) and out["repeatable"]
    assert out["error"] is not None and "state" in out["error"]
    # The same observation and seed through our own engine gives the same first action.
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (3, 224, 224), dtype=np.uint8).transpose(1, 2, 0) for _ in range(3)]
    from services.common.types import Observation

    obs = Observation(
        images=dict(zip(emb.VLA_CAMERAS, frames, strict=True)),
        prompt="fold the towel",
        state=np.zeros(63),
        force=np.zeros(14),
        tactile=np.zeros(60),
    )
    np.testing.assert_allclose(out["first_row"], engine.infer_blocking(obs, seed=7).actions[0], atol=1e-6)
