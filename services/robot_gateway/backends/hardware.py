"""``hardware``: a real robot behind the driver protocol (``protocol.py``), in wall time.

The vendor SDK adapter is a driver process that speaks the protocol; this backend is its client.
With ``spawn=`` it starts the reference driver (the sim in a separate process) itself, which is
how tests and ``--backend hardware`` without a robot exercise this path for real.

Deadline accounting: every command carries a deadline (``deadline_frac`` of a tick from now); a
command the driver applied late, or whose round trip exceeded it, is counted in
``deadline_misses`` and logged (rate-limited). Tick overruns are counted by the loop's pacer.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from services.common import embodiment as emb
from services.common.errors import UnavailableError
from services.robot_gateway.backends import protocol as p
from services.robot_gateway.backends.base import ClockSpec, JointLimits, RobotBackend, RobotState
from services.robot_gateway.backends.registry import register_backend

log = logging.getLogger(__name__)


@register_backend("hardware")
class HardwareBackend(RobotBackend):
    """Client of a robot driver.

    Args:
        address: ``unix:/path`` or ``tcp:host:port`` of the driver.
        spawn: start the reference driver with this simulated robot (``mujoco`` | ``null``); None: connect only.
        scene: scene of the spawned reference driver.
        connect_timeout_s: how long to wait for the driver to accept.
        request_timeout_s: socket timeout of one request.
        deadline_frac: a command must be applied within this fraction of a tick.
    """

    name = "hardware"

    def __init__(self, address: str = "", spawn: str | None = None, scene: str = "tabletop",
                 control_hz: float = emb.CONTROL_HZ, connect_timeout_s: float = 60.0, request_timeout_s: float = 2.0,
                 deadline_frac: float = 0.5, clock: str = "wall") -> None:  # fmt: skip
        self.address = address or f"unix:{tempfile.gettempdir()}/dexmode-robot-{os.getpid()}.sock"
        self.spawn, self.scene = spawn, scene
        self.clock = ClockSpec(mode="wall", control_hz=control_hz)
        self.connect_timeout_s, self.request_timeout_s = connect_timeout_s, request_timeout_s
        self.deadline_frac = deadline_frac
        self._sock: socket.socket | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._limits: JointLimits | None = None
        self._id = 0
        self.hello: dict[str, Any] = {}
        self.deadline_misses = 0
        self._last_miss_log = 0.0
        self._connected = False

    def connect(self) -> None:
        if self._connected:
            return
        if self.spawn and self._proc is None:
            cmd = [sys.executable, "-m", "services.robot_gateway.backends.driver", "--listen", self.address,
                   "--robot", self.spawn, "--scene", self.scene]  # fmt: skip
            self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        self._sock = self._dial()
        self.hello = self._call("hello", protocol=p.PROTOCOL_VERSION)
        if self.hello.get("protocol") != p.PROTOCOL_VERSION:
            raise UnavailableError(f"driver speaks protocol {self.hello.get('protocol')}, need {p.PROTOCOL_VERSION}")
        if list(self.hello.get("joint_names", [])) != list(emb.JOINT_NAMES):
            raise UnavailableError("driver joint names differ from the embodiment contract")
        self._limits = JointLimits(*(p.unf32(self.hello[k], emb.STATE_DIM, k) for k in ("lower", "upper", "max_delta")))
        self._connected = True

    def _dial(self) -> socket.socket:
        fam, addr = p.parse_address(self.address)
        t_end = time.monotonic() + self.connect_timeout_s
        while True:
            if self._proc is not None and self._proc.poll() is not None:
                raise UnavailableError(f"reference driver exited with {self._proc.returncode}")
            sock = socket.socket(fam, socket.SOCK_STREAM)
            try:
                sock.connect(addr)
                sock.settimeout(self.request_timeout_s)
                if fam == socket.AF_INET:
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                return sock
            except OSError as exc:
                sock.close()
                if time.monotonic() > t_end:
                    raise UnavailableError(f"no robot driver at {self.address}: {exc}") from None
                time.sleep(0.1)

    def disconnect(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(Exception):
                self._call("bye")
            self._sock.close()
            self._sock = None
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
            self._proc = None
        self._connected = False

    def _call(self, op: str, **fields: Any) -> dict[str, Any]:
        if self._sock is None:
            raise UnavailableError("robot driver not connected")
        self._id += 1
        try:
            p.send_msg(self._sock, {"op": op, "id": self._id, **fields})
            ans = p.recv_msg(self._sock)
        except OSError as exc:
            raise UnavailableError(f"robot driver {op} failed: {exc}") from None
        if not ans.get("ok"):
            raise UnavailableError(f"robot driver refused {op}: {ans.get('error')}")
        return ans

    def reset(self, seed: int = 0) -> RobotState:
        return p.decode_state(self._call("reset", seed=int(seed))["state"])

    def read_state(self) -> RobotState:
        return p.decode_state(self._call("state")["state"])

    def send_command(self, target: np.ndarray) -> np.ndarray:
        t0 = time.time()
        budget = self.deadline_frac * self.clock.dt
        ans = self._call("command", target=p.f32(target), seq=self._id, deadline=t0 + budget)
        if ans.get("late") or time.time() - t0 > budget:
            self._miss(time.time() - t0)
        return p.unf32(ans["sent"], emb.STATE_DIM, "sent")

    def _miss(self, rtt: float) -> None:
        self.deadline_misses += 1
        now = time.monotonic()
        if now - self._last_miss_log > 1.0:
            self._last_miss_log = now
            log.warning("command deadline missed (rtt %.2f ms, %d misses so far)", rtt * 1e3, self.deadline_misses)

    def render(self, cameras: Sequence[str], height: int, width: int) -> Mapping[str, np.ndarray]:
        ans = self._call("render", cameras=list(cameras), height=int(height), width=int(width))
        return {k: np.frombuffer(v, dtype=np.uint8).reshape(height, width, 3) for k, v in ans["images"].items()}

    def limits(self) -> JointLimits:
        if self._limits is None:
            raise UnavailableError("robot driver not connected")
        return self._limits

    def info(self) -> dict[str, object]:
        """The driver's facts; ``scene`` when the driver serves one (a reference driver over the sim)."""
        out = {**super().info(), "driver": self.hello.get("robot", ""), "address": self.address,
               "deadline_misses": self.deadline_misses}  # fmt: skip
        if self.hello.get("scene"):
            out["scene"] = self.hello["scene"]
        return out
