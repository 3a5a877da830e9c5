"""The teleop gateway's core: one operator station, its devices, retargeting and feedback (DESIGN §12).

Transport-free: the WebSocket and gRPC adapters turn wire messages into maps (PROTOCOL.md), call
:meth:`TeleopCore.connect`, :meth:`TeleopCore.reading` and :meth:`TeleopCore.disconnect` on the event loop, and
send what each session's :class:`Outbox` yields. A reading is parsed, ordered, retargeted and forwarded as one
robot command at once (no batching, so the device → robot latency is the path's own). Robot feedback arrives on
the link's thread and is handed to the loop; each tick is turned into the device fields once and rendered per
session (its ``acked_seq``, its frames, its privileged state).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common.errors import ConflictError, DecodeError
from services.common.teleop import Feedback, TeleopCommand
from services.teleop_gateway.calibration import calibration_dir, load_for
from services.teleop_gateway.config import TeleopConfig
from services.teleop_gateway.haptics import VibroCurve
from services.teleop_gateway.link import RobotLink
from services.teleop_gateway.readings import Hello, Reading, SeqGuard, parse_message
from services.teleop_gateway.retarget import Retargeter

log = logging.getLogger(__name__)


class Outbox:
    """What one session still has to send: control messages in order, and at most one (the newest) tick."""

    def __init__(self) -> None:
        self._queue: deque[tuple[str, Any]] = deque()
        self._has_tick = False
        self._ready = asyncio.Event()
        self.closed = False
        self.skipped = 0
        """Ticks replaced by a newer one before this session sent them (a slow device)."""

    def control(self, msg: dict[str, Any]) -> None:
        self._queue.append(("control", msg))
        self._ready.set()

    def greet(self, msg: dict[str, Any]) -> None:
        """Queue the session's ``welcome`` ahead of everything: a robot tick may have arrived since the session
        joined the fan-out, while the welcome waited for the link, and the protocol's first message is the welcome."""
        self._queue.appendleft(("control", msg))
        self._ready.set()

    def tick(self, tick: Tick) -> None:
        if self._has_tick:
            for i in range(len(self._queue) - 1, -1, -1):
                if self._queue[i][0] == "tick":
                    self._queue[i] = ("tick", tick)
                    self.skipped += 1
                    return
        self._queue.append(("tick", tick))
        self._has_tick = True
        self._ready.set()

    def close(self) -> None:
        self.closed = True
        self._ready.set()

    async def get(self) -> tuple[str, Any] | None:
        """The next item, waiting for one; None once closed and empty."""
        while not self._queue:
            if self.closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        kind, item = self._queue.popleft()
        if kind == "tick":
            self._has_tick = False
        return kind, item


@dataclass
class Tick:
    """One robot tick, in device fields, shared by every session (rendered per session by ``render``)."""

    fields: dict[str, Any]
    frames: dict[str, bytes]
    frames_version: int
    sim_state: bytes


@dataclass(eq=False)
class Session:
    """One connected device."""

    hello: Hello
    outbox: Outbox = field(default_factory=Outbox)
    guard: SeqGuard = field(default_factory=SeqGuard)
    pending: deque[tuple[int, int]] = field(default_factory=deque)
    """Forwarded, not yet acknowledged: (gateway seq, device seq)."""
    acked: int = 0
    frames_sent: int = 0
    readings: int = 0
    errors: int = 0


@dataclass
class Station:
    """The operator station that holds the robot, with its operator's retargeting."""

    name: str
    operator: str
    retargeter: Retargeter
    calibration_source: str
    sessions: dict[str, Session] = field(default_factory=dict)


class TeleopCore:
    """Devices in, robot commands out, feedback back (every method on the event loop but :meth:`on_feedback`).

    Args:
        cfg: the gateway's settings.
        link: the robot link (its callbacks are this core's ``on_feedback`` / ``on_link``).
        loop: the event loop the adapters run on.
    """

    def __init__(self, cfg: TeleopConfig, link: RobotLink, loop: asyncio.AbstractEventLoop) -> None:
        self.cfg, self.link, self.loop = cfg, link, loop
        self.station: Station | None = None
        self.viewers: set[Outbox] = set()
        self.vibro = VibroCurve(cfg.vibro_f0_n, cfg.vibro_f1_n, cfg.vibro_gamma)
        self.calibration_dir = Path(cfg.calibration_dir) if cfg.calibration_dir else calibration_dir()
        self._seq = itertools.count(1)
        self._frames: dict[str, bytes] = {}
        self._frames_version = 0
        self.last_tick: Tick | None = None
        self.pedals: dict[str, Any] = {"left": False, "right": False}
        """The station's newest pedal state (for the view)."""
        self.counters: dict[str, int] = {"readings": 0, "forwarded": 0, "refused": 0, "errors": 0, "dropped": 0}
        self.ticks = 0

    # --- devices --------------------------------------------------------------------------------

    def connect(self, hello: Hello) -> Session:
        """Admit a device to the station that holds the robot (or make its station the one).

        Raises:
            ConflictError: another station holds the robot, the device name is taken, or the operator differs.
            UnavailableError: the robot gateway does not answer (its joint limits are needed to retarget).
        """
        st = self.station
        if st is not None and st.sessions:
            if hello.station != st.name:
                self.counters["refused"] += 1
                raise ConflictError(f"the robot is operated by station {st.name!r}; {hello.station!r} refused")
            if hello.device in st.sessions:
                self.counters["refused"] += 1
                raise ConflictError(f"device {hello.device!r} of station {st.name!r} is already connected")
            if hello.operator and hello.operator != st.operator:
                self.counters["refused"] += 1
                raise ConflictError(f"station {st.name!r} is operated by {st.operator!r}, not {hello.operator!r}")
        else:
            lower, upper = self.link.limits()
            cal = load_for(hello.operator, self.calibration_dir)
            rt = Retargeter(cal, lower, upper, neck_neutral=self.cfg.neck_neutral, torso=self.cfg.torso)
            st = self.station = Station(hello.station, hello.operator, rt, cal.source)
        session = Session(hello)
        st.sessions[hello.device] = session
        if len(st.sessions) == 1:
            self.link.open()
        log.info("device %s/%s connected (operator %r)", hello.station, hello.device, st.operator)
        return session

    async def wait_link(self, timeout_s: float = 2.0) -> bool:
        """Wait (up to ``timeout_s``) for the robot link a first device opened, so that its readings are forwarded
        from the first one; True when it is up."""
        t_end = self.loop.time() + timeout_s
        while self.link.state != "up" and self.loop.time() < t_end:
            await asyncio.sleep(0.005)
        return self.link.state == "up"

    def welcome(self, session: Session) -> dict[str, Any]:
        st = self.station
        assert st is not None
        h = session.hello
        return {"type": "welcome", "station": h.station, "device": h.device, "operator": st.operator,
                "calibration": st.calibration_source, "link": self.link.state}  # fmt: skip

    def disconnect(self, session: Session) -> None:
        session.outbox.close()
        st = self.station
        if st is None or st.sessions.get(session.hello.device) is not session:
            return
        del st.sessions[session.hello.device]
        log.info("device %s/%s disconnected", st.name, session.hello.device)
        if not st.sessions:
            self.link.close()  # the robot holds at once
            self.station = None
            self.pedals = {"left": False, "right": False}

    def reading(self, session: Session, msg: Mapping[str, Any]) -> None:
        """Parse, order, retarget and forward one reading.

        Raises:
            DecodeError / ValidationError: a reading that is malformed or out of order (nothing is forwarded).
        """
        self.counters["readings"] += 1
        session.readings += 1
        reading = parse_message(msg)
        if not isinstance(reading, Reading):
            raise DecodeError("type", "hello was already sent; expected a reading")
        session.guard.check(reading.seq)
        st = self.station
        assert st is not None
        targets = st.retargeter.retarget(reading)
        if reading.pedals is not None:
            p = reading.pedals
            self.pedals = {"left": p.left, "right": p.right, "skill": p.skill, "axis": p.axis}
        if self.link.state != "up":
            self.counters["dropped"] += 1
            return
        seq = next(self._seq)
        cmd = TeleopCommand(seq, targets, reading.pedals, reading.t, st.operator)
        try:
            self.link.send(cmd)
        except Exception:
            self.counters["dropped"] += 1
            return
        self.counters["forwarded"] += 1
        session.pending.append((seq, reading.seq))
        if len(session.pending) > 4096:  # a robot that never acknowledges must not grow this forever
            session.pending.popleft()

    def error(self, session: Session | None, exc: Exception, seq: int | None = None, code: int = 400) -> dict[str, Any]:
        """The ``error`` message for a refused reading or hello (counted)."""
        self.counters["errors"] += 1
        if session is not None:
            session.errors += 1
        one_line = " ".join(str(exc).split())
        return {"type": "error", "code": code, "seq": seq if seq is not None else -1, "error": one_line}

    # --- feedback -------------------------------------------------------------------------------

    def on_feedback(self, fb: Feedback) -> None:
        """On the link's thread: hand the tick to the loop."""
        self.loop.call_soon_threadsafe(self._tick, fb)

    def on_link(self, state: str, reason: str) -> None:
        """On the link's thread: tell every device and viewer the link changed."""
        self.loop.call_soon_threadsafe(self._link_changed, state, reason)

    def _link_changed(self, state: str, reason: str) -> None:
        tick = self.last_tick
        if tick is None:
            return
        tick = Tick({**tick.fields, "link": state}, tick.frames, tick.frames_version, b"")
        self._fan_out(tick)

    def _tick(self, fb: Feedback) -> None:
        self.ticks += 1
        if fb.jpeg:  # the robot sends frames only when they are new: relay its JPEG bytes as they came
            self._frames, self._frames_version = dict(fb.jpeg), self._frames_version + 1
        tactile = np.asarray(fb.tactile, dtype=np.float32)
        fields = {
            "type": "feedback", "step": int(fb.step), "t": float(fb.timestamp),
            "episode": getattr(fb, "episode_id", ""), "link": self.link.state, "estop": bool(fb.estop),
            "hand_sources": list(fb.hand_sources), "state": np.asarray(fb.state, dtype=np.float32).tolist(),
            "torque": np.asarray(fb.force, dtype=np.float32).tolist(), "wrench": tactile.tolist(),
            "contacts": self.vibro.contacts(tactile).tolist(), "vibro": self.vibro.intensities(tactile).tolist(),
        }  # fmt: skip
        tick = Tick(fields, self._frames, self._frames_version, getattr(fb, "sim_state", b""))
        self.last_tick = tick
        st = self.station
        if st is not None:
            st.retargeter.seed_from_state(fb.state)  # a side no device drives holds where the robot is
            for s in st.sessions.values():
                while s.pending and s.pending[0][0] <= fb.acked_seq:
                    s.acked = s.pending.popleft()[1]
        self._fan_out(tick)

    def _fan_out(self, tick: Tick) -> None:
        st = self.station
        if st is not None:
            for s in st.sessions.values():
                if s.hello.feedback:
                    s.outbox.tick(tick)
        for viewer in self.viewers:
            viewer.tick(tick)

    def render(self, session: Session, tick: Tick) -> dict[str, Any]:
        """The ``feedback`` message of ``tick`` for ``session``: its ack, new frames and state when it asked."""
        st = self.station
        msg = {**tick.fields, "acked_seq": session.acked, "clamped": st.retargeter.clamped if st else 0}
        if session.hello.images and tick.frames_version > session.frames_sent:
            msg["images"] = tick.frames
            session.frames_sent = tick.frames_version
        if session.hello.privileged and tick.sim_state:
            msg["sim_state"] = tick.sim_state
        return msg

    def status(self) -> dict[str, Any]:
        """``GET /v1/status``: the station, its devices, the link, the counters."""
        st = self.station
        devices = (
            [
                {
                    "device": d,
                    "readings": s.readings,
                    "errors": s.errors,
                    "acked_seq": s.acked,
                    "skipped_ticks": s.outbox.skipped,
                }
                for d, s in st.sessions.items()
            ]  # fmt: skip
            if st
            else []
        )
        return {
            "station": st.name if st else None, "operator": st.operator if st else None,
            "calibration": st.calibration_source if st else None, "devices": devices,
            "link": {"state": self.link.state, "reason": self.link.reason, "opened": self.link.opened},
            "clamped": st.retargeter.clamped if st else 0, "ticks": self.ticks, "viewers": len(self.viewers),
            "counters": dict(self.counters), "time": time.time(),
        }  # fmt: skip
