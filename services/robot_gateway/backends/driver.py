"""Reference robot driver: any backend (the sim by default) served over the driver protocol.

It stands in for a vendor SDK adapter and runs in its own process, so the gateway's ``hardware``
backend is exercised for real. Like a robot, it runs on its own clock: a servo thread applies the
latest target every control period in wall time; requests only read state or set targets.

    python -m services.robot_gateway.backends.driver --listen unix:/tmp/dexmode-robot.sock --robot mujoco
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import threading
import time
from typing import Any

import numpy as np

from services.common import embodiment as emb
from services.robot_gateway.backends import protocol as p
from services.robot_gateway.backends.base import RobotBackend

log = logging.getLogger(__name__)


class ReferenceDriver:
    """Serve ``backend`` (stepped by a wall-clock servo thread) on ``address``.

    Args:
        backend: the simulated robot; its ``send_command`` advances one control period.
        address: ``unix:/path`` or ``tcp:host:port``.
        watchdog_s: with no command for this long, keep holding the last target (and say so once).
        record: append every received target (raw float32 ``[63]``) to this file, for tests.
    """

    def __init__(self, backend: RobotBackend, address: str, watchdog_s: float = 0.2, record: str = "") -> None:
        self.backend, self.address, self.watchdog_s = backend, address, watchdog_s
        self._record = open(record, "ab", buffering=0) if record else None  # noqa: SIM115  (lives with the driver)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._target: np.ndarray | None = None
        self._last_cmd = 0.0
        self.received = 0
        self.ticks = 0

    def serve_forever(self) -> None:
        """Accept one gateway at a time until stopped."""
        self.backend.connect()
        self._target = self.backend.read_state().qpos.copy()
        threading.Thread(target=self._servo, name="servo", daemon=True).start()
        fam, addr = p.parse_address(self.address)
        if fam == socket.AF_UNIX and os.path.exists(addr):
            os.unlink(addr)
        with socket.socket(fam, socket.SOCK_STREAM) as srv:
            if fam == socket.AF_INET:
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(addr)
            srv.listen(1)
            srv.settimeout(0.2)
            log.info("reference driver listening on %s", self.address)
            while not self._stop.is_set():
                try:
                    conn, _ = srv.accept()
                except TimeoutError:
                    continue
                with conn:
                    self._session(conn)

    def stop(self) -> None:
        self._stop.set()

    def _servo(self) -> None:
        dt, nxt = self.backend.clock.dt, time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                if self._target is not None:
                    try:
                        self.backend.send_command(self._target)
                        self.ticks += 1
                    except Exception:  # a servo loop keeps running; the error is in the driver's log
                        log.exception("servo step failed")
            nxt += dt
            time.sleep(max(0.0, nxt - time.perf_counter()))

    def _session(self, conn: socket.socket) -> None:
        if conn.family == socket.AF_INET:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while not self._stop.is_set():
            try:
                req = p.recv_msg(conn)
            except Exception:
                return
            rid = req.get("id", 0)
            try:
                out = self._handle(req)
                p.send_msg(conn, {"id": rid, "ok": True, **out})
            except Exception as exc:  # report and carry on: one bad request does not end the session
                p.send_msg(conn, {"id": rid, "ok": False, "error": f"{type(exc).__name__}: {exc}"})
            if req.get("op") == "bye":
                return

    def _handle(self, req: dict[str, Any]) -> dict[str, Any]:
        op, b = req.get("op"), self.backend
        if op == "hello":
            lim = b.limits()
            return {"protocol": p.PROTOCOL_VERSION, "robot": f"reference:{b.name}", "control_hz": b.clock.control_hz,
                    "joint_names": list(emb.JOINT_NAMES), "lower": p.f32(lim.lower), "upper": p.f32(lim.upper),
                    "max_delta": p.f32(lim.max_delta), "cameras": list(emb.CAMERAS),
                    "scene": str(b.info().get("scene", ""))}  # fmt: skip
        if op == "reset":
            with self._lock:
                st = b.reset(int(req.get("seed", 0)))
                self._target = st.qpos.copy()
            return {"state": p.encode_state(st)}
        if op == "state":
            with self._lock:
                return {"state": p.encode_state(b.read_state())}
        if op == "command":
            target = p.unf32(req["target"], emb.STATE_DIM, "target")
            lim = b.limits()
            sent = np.clip(target, lim.lower, lim.upper).astype(np.float32)
            with self._lock:
                self._target = sent
                self.received += 1
            if self._record is not None:
                self._record.write(p.f32(target))
            late = time.time() > float(req.get("deadline", float("inf")))
            return {"sent": p.f32(sent), "late": late}
        if op == "render":
            with self._lock:
                imgs = b.render(list(req["cameras"]), int(req["height"]), int(req["width"]))
            return {"images": {k: np.ascontiguousarray(v, dtype=np.uint8).tobytes() for k, v in imgs.items()}}
        if op == "bye":
            return {}
        raise ValueError(f"unknown op {op!r}")


def main(argv: list[str] | None = None) -> None:
    """Run the reference driver (see the module docstring)."""
    from services.robot_gateway.backends.registry import backend_options, make_backend

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", default="unix:/tmp/dexmode-robot.sock")
    ap.add_argument("--robot", default="mujoco", help="backend simulated behind the protocol (mujoco | null)")
    ap.add_argument("--scene", default="tabletop")
    ap.add_argument("--record", default="", help="append every received target (raw float32 [63]) to this file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s driver %(levelname)s %(message)s")
    opts = backend_options(args.robot, clock="lockstep", scene=args.scene)  # the robot's own clock: lockstep
    ReferenceDriver(make_backend(args.robot, opts), args.listen, record=args.record).serve_forever()


if __name__ == "__main__":
    main()
