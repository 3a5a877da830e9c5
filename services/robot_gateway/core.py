"""The one gateway core (STYLE §7): REST routes and the gRPC servicer are thin adapters over it.

It owns the backend connection, the episode lifecycle (one active episode per robot), the e-stop,
the one operator stream, the teleop inbox and the feedback hub.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from services.common import embodiment as emb
from services.common.errors import ConflictError, NotFoundError, UnavailableError, ValidationError
from services.common.tasks import task_info
from services.common.teleop import Pedals
from services.robot_gateway.backends.base import RobotBackend
from services.robot_gateway.clients import MakeInfer
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.loop import ControlLoop, LoopDeps, OpenCopilot
from services.robot_gateway.sinks import EpisodeSink, MemorySink, TeeSink
from services.robot_gateway.stats import GatewayTotals
from services.robot_gateway.teleop import FeedbackHub, TeleopInbox

SinkFactory = Callable[[str, EpisodeSpec], EpisodeSink]
"""(episode id, spec) -> the episode log sink for it."""


class GatewayCore:
    """Episode lifecycle, e-stop and robot state for one robot.

    Args:
        cfg: gateway configuration.
        backend: the robot (connected by :meth:`start`).
        sink_factory: builds the episode log sink of each episode (None: memory only).
        make_infer: per episode, the VLA chunk source (None: VLA-driven episodes hold).
        open_copilot: copilot stream opener (None: copilot hands hold).
        copilot_hz: copilot observation rate (from the server's ListSkills when known).
    """

    def __init__(
        self,
        cfg: GatewayConfig,
        backend: RobotBackend,
        sink_factory: SinkFactory | None = None,
        make_infer: MakeInfer | None = None,
        open_copilot: OpenCopilot | None = None,
        copilot_hz: float | None = None,
        keep_episodes: int = 100,
    ) -> None:
        self.cfg, self.backend = cfg, backend
        self._sink_factory, self._make_infer, self._open_copilot = sink_factory, make_infer, open_copilot
        self.copilot_hz = copilot_hz or cfg.copilot_hz
        self.teleop, self.feedback = TeleopInbox(), FeedbackHub()
        self.estop_event = threading.Event()
        self.backend_lock = threading.Lock()
        self._lock = threading.Lock()
        self._episodes: OrderedDict[str, ControlLoop] = OrderedDict()
        self._views: dict[str, MemorySink] = {}
        self._keep = keep_episodes
        self._operator = False
        self.started_at = time.time()
        self.totals = GatewayTotals()
        """Every episode's counters added up, for ``/metrics``: they never reset while the gateway runs."""

    def start(self) -> None:
        with self.backend_lock:
            self.backend.connect()

    def shutdown(self, timeout: float = 5.0) -> None:
        """Stop the active episode and disconnect the backend."""
        loop = self.active()
        if loop is not None:
            loop.stop("shutdown")
            loop.join(timeout)
        with self.backend_lock:
            self.backend.disconnect()

    # --- episodes -------------------------------------------------------------------------------

    def active(self) -> ControlLoop | None:
        with self._lock:
            return next((e for e in reversed(self._episodes.values()) if e.active), None)

    def latest(self) -> ControlLoop | None:
        """The active episode, else the most recent one."""
        with self._lock:
            return self.active_locked() or (next(reversed(self._episodes.values())) if self._episodes else None)

    def active_locked(self) -> ControlLoop | None:
        return next((e for e in reversed(self._episodes.values()) if e.active), None)

    def create_episode(self, spec: EpisodeSpec) -> dict[str, Any]:
        """Start an episode; ConflictError when one is active or the e-stop is engaged."""
        with self._lock:
            running = next((e for e in self._episodes.values() if e.active), None)
            if running is not None:
                raise ConflictError(f"episode {running.id} is still active on {self.cfg.robot_id}; stop it first")
            if self.estop_event.is_set():
                raise ConflictError("e-stop is engaged; POST /v1/estop/reset first")
            if not self.backend.connected:
                raise ConflictError("the robot backend is not connected")
            scene = self.backend.info().get("scene")
            if scene and task_info(spec.task).scene != scene:
                raise ValidationError("task", f"{spec.task!r} runs in scene {task_info(spec.task).scene!r}; "
                                      f"this robot serves {scene!r}")  # fmt: skip
            hz = self.backend.clock.control_hz
            if spec.image_hz is not None and spec.image_hz > hz:
                raise ValidationError("image_hz", f"must be <= the control rate {hz:g} Hz, got {spec.image_hz:g}")
            eid = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:8]
            view = MemorySink(keep=200)
            sink: EpisodeSink = view
            if self._sink_factory is not None:
                sink = TeeSink(self._sink_factory(eid, spec), view)
            self.teleop.clear()
            infer = self._make_infer(spec) if self._make_infer is not None and spec.needs_vla else None
            deps = LoopDeps(
                self.backend, sink, infer, self._open_copilot, self.teleop, self.feedback,
                self.estop_event, self.backend_lock, self.copilot_hz, totals=self.totals,
            )  # fmt: skip
            loop = ControlLoop(eid, spec, self.cfg, deps)
            self._episodes[eid], self._views[eid] = loop, view
            while len(self._episodes) > self._keep:
                old, _ = self._episodes.popitem(last=False)
                self._views.pop(old, None)
            loop.start()
        return loop.snapshot()

    def _get(self, eid: str) -> ControlLoop:
        with self._lock:
            if eid not in self._episodes:
                raise NotFoundError(f"no episode {eid!r} on {self.cfg.robot_id}")
            return self._episodes[eid]

    def get_episode(self, eid: str, events: int = 50) -> dict[str, Any]:
        """Status, step and metrics of one episode, with its latest events."""
        snap = self._get(eid).snapshot()
        view = self._views.get(eid)
        if view is not None:
            snap["events"] = [{"kind": k, "step": s, **f} for k, s, f in view.events[-events:] if k != "start"]
        return snap

    def list_episodes(self) -> list[dict[str, Any]]:
        with self._lock:
            loops = list(self._episodes.values())
        return [
            {"id": e.id, "status": e.status, "step": e.step, "task": e.spec.task, "mode": e.spec.mode} for e in loops
        ]

    def stop_episode(self, eid: str, timeout: float = 5.0) -> dict[str, Any]:
        """Stop an episode (idempotent) and wait for its last tick to be logged."""
        loop = self._get(eid)
        loop.stop("stopped")
        loop.join(timeout)
        return loop.snapshot()

    # --- e-stop, teleop, state -----------------------------------------------------------------

    def estop(self, reason: str = "") -> dict[str, Any]:
        """Hold the robot and refuse motion until :meth:`reset_estop`."""
        self.estop_event.set()  # at once, before the lock: the next tick holds whatever it is doing
        loop = self.active()
        if loop is not None:
            with self.backend_lock:
                loop.post_event("estop", reason=reason)
        return {"estop": True}

    def reset_estop(self) -> dict[str, Any]:
        loop = self.active()
        with self.backend_lock:  # between ticks: the first tick that moves again also logs the reset
            was = self.estop_event.is_set()
            self.estop_event.clear()
            if loop is not None and was:
                loop.post_event("estop_reset")
        return {"estop": False}

    def open_operator_stream(self) -> None:
        """Claim the robot's one operator stream; ConflictError while another one is open."""
        with self._lock:
            if self._operator:
                raise ConflictError(f"robot {self.cfg.robot_id} already has an operator stream")
            self._operator = True
            self.feedback.streams += 1
        self.teleop.mark_live()

    def close_operator_stream(self) -> None:
        """The operator stream ended (closed, cancelled, or its client died): the next tick holds."""
        self.teleop.mark_stale()
        with self._lock:
            self._operator = False
            self.feedback.streams -= 1

    def teleop_command(self, seq: int, arm: Any, hand: Any, body: Any, pedals: Pedals | None) -> None:
        """Merge one operator command; it only moves the robot in a teleop or shared episode."""
        self.teleop.update(seq, arm, hand, body, pedals)

    def robot_limits(self) -> dict[str, Any]:
        """The backend's joint limits by embodiment joint: names, position limits and per-tick delta limit."""
        if not self.backend.connected:
            raise UnavailableError("the robot backend is not connected")
        lim = self.backend.limits()
        return {"joints": list(emb.JOINT_NAMES), "lower": lim.lower.tolist(), "upper": lim.upper.tolist(),
                "max_delta": lim.max_delta.tolist()}  # fmt: skip

    def robot_state(self) -> dict[str, Any]:
        """The newest state: from the running loop, else read from the backend."""
        loop = self.active()
        st = getattr(loop, "_last_state", None) if loop is not None else None
        if st is None:
            with self.backend_lock:
                st = self.backend.read_state() if self.backend.connected else None
        out: dict[str, Any] = {"robot_id": self.cfg.robot_id, "estop": self.estop_event.is_set(), **self.backend.info()}
        out["episode"] = loop.id if loop is not None else None
        out["connected"] = self.backend.connected
        if st is not None:
            out.update(time=st.time, qpos=st.qpos.tolist(), qvel=st.qvel.tolist(), force=st.force.tolist(),
                       tactile=st.tactile.tolist())  # fmt: skip
        return out

    def ready(self) -> tuple[bool, str]:
        if not self.backend.connected:
            return False, "backend not connected"
        return True, "ok"
