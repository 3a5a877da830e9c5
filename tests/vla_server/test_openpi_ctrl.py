"""openpi control frames (``__ctrl__``) on the websocket endpoint, with a real websocket client."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from services.vla_server.openpi import CLOSE_BAD_INPUT, packb, unpackb
from services.vla_server.server import ServerThread
from tests.vla_server.conftest import make_engine, make_server
from tests.vla_server.test_vla_openpi import aloha_obs, ws_url


@pytest.fixture(scope="module")
def server() -> Iterator[ServerThread]:
    srv = make_server(make_engine(), openpi_port=0)
    yield srv
    srv.stop()


def test_an_episode_of_control_frames_and_observations_on_one_connection(
    server: ServerThread, caplog: pytest.LogCaptureFixture
) -> None:
    """Each frame gets exactly one binary reply (what openpi's client waits for); fields that share a name with
    a log record's own attributes are logged without clashing."""
    caplog.set_level(logging.INFO, "services.vla_server.openpi.server")
    start = {"__ctrl__": "episode_start", "__name__": "run-3", "__msg__": "hi", "__episode_id__": 3, "blob": [1]}
    with connect(ws_url(server), compression=None, max_size=None) as ws:
        unpackb(ws.recv())  # metadata
        ws.send(packb(start))
        assert unpackb(ws.recv()) == {"__ctrl__": "episode_start", "ok": True}
        for seed in (1, 2):
            ws.send(packb(aloha_obs(seed)))
            reply = unpackb(ws.recv())
            assert reply["actions"].shape == (50, 64) and reply["actions"].dtype == np.float32
        ws.send(packb({"__ctrl__": "episode_end", "__success__": True}))
        assert unpackb(ws.recv()) == {"__ctrl__": "episode_end", "ok": True}
        ws.send(packb(aloha_obs(3)))  # the connection goes on after an episode ends
        assert unpackb(ws.recv())["actions"].shape == (50, 64)
    logged = {r.getMessage(): r.ctrl for r in caplog.records if hasattr(r, "ctrl")}  # type: ignore[attr-defined]
    assert logged["openpi episode_start"] == {"name": "run-3", "msg": "hi", "episode_id": 3}
    assert logged["openpi episode_end"] == {"success": True}


@pytest.mark.parametrize("kind", ["reboot", 5, None])
def test_an_unknown_control_frame_is_bad_input(server: ServerThread, kind: object) -> None:
    with connect(ws_url(server), compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(packb({"__ctrl__": kind}))
        text = ws.recv()
        assert isinstance(text, str) and "__ctrl__" in text and "episode_start" in text
        with pytest.raises(ConnectionClosed) as info:
            ws.recv()
        assert info.value.rcvd is not None and info.value.rcvd.code == CLOSE_BAD_INPUT
