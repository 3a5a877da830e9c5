"""The 50 Hz control loop of one episode (DESIGN §8).

One tick, on the loop thread only:
(lockstep teleop: wait for the operator's next command) -> read backend -> place arrived chunks ->
(maybe) build an observation for the next chunk -> decide hand sources -> compose -> safety -> send ->
cameras -> log -> feedback -> pace.
Inference and copilot streams run on their own threads; nothing here waits on the network
(except lockstep, which waits on purpose: for each chunk, converting the wait into ticks, and in a teleop or
shared episode for each operator command, so that one command drives one tick and none is lost).

While an operator streams, each tick's feedback carries the stereo head frames at ``feedback_hz`` and the
sim's full state after the tick; the episode's initial state is published once before the first tick
(step -1), so an operator can compute its first command from it.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections import deque
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common import embodiment as emb
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL
from services.common.tasks import task_info
from services.common.teleop import Feedback, Pedals, TeleopTargets
from services.common.types import Observation
from services.robot_gateway import arbiter
from services.robot_gateway.backends.base import RobotBackend, RobotState
from services.robot_gateway.cameras import EpisodeCameras, every
from services.robot_gateway.chunks import ChunkBuffer
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.copilot_hands import CopilotHands, OpenCopilot
from services.robot_gateway.pacing import Pacer
from services.robot_gateway.safety import SafetyLayer
from services.robot_gateway.scheduler import ChunkScheduler, InferFn
from services.robot_gateway.sinks import EpisodeSink, TickRecord
from services.robot_gateway.stats import GatewayTotals, LoopStats
from services.robot_gateway.teleop import FeedbackHub, TeleopInbox

log = logging.getLogger(__name__)
_NAN64 = np.full(emb.ACTION_DIM, np.nan, dtype=np.float32)


@dataclass
class LoopDeps:
    """What a loop needs from the gateway; the core builds one per episode."""

    backend: RobotBackend
    sink: EpisodeSink
    infer: InferFn | None = None
    open_copilot: OpenCopilot | None = None
    teleop: TeleopInbox = field(default_factory=TeleopInbox)
    feedback: FeedbackHub | None = None
    estop: threading.Event = field(default_factory=threading.Event)
    backend_lock: threading.Lock = field(default_factory=threading.Lock)
    copilot_hz: float = 20.0
    totals: GatewayTotals = field(default_factory=GatewayTotals)
    """The gateway's counters across episodes (its ``/metrics``); the loop adds its own to them."""


class ControlLoop:
    """Runs one episode on its own thread; :meth:`stop` ends it after the current tick."""

    def __init__(self, episode_id: str, spec: EpisodeSpec, cfg: GatewayConfig, deps: LoopDeps) -> None:
        self.id, self.spec, self.cfg, self.deps = episode_id, spec, cfg, deps
        self.safety = SafetyLayer(deps.backend.limits())
        self.buffer = ChunkBuffer(ensemble=spec.temporal_ensemble)
        clock = deps.backend.clock
        self.dt = clock.dt
        self.scheduler: ChunkScheduler | None = None
        if spec.needs_vla and deps.infer is not None:
            self.scheduler = ChunkScheduler(
                deps.infer, spec.chunk_threshold, self.dt, lockstep=clock.mode == "lockstep",
                fixed_latency_ticks=clock.lockstep_latency_ticks or cfg.lockstep_latency_ticks,
                real_time_chunking=spec.real_time_chunking, episode_id=episode_id,
            )  # fmt: skip
        self.pacer = Pacer(self.dt, paced=clock.mode != "lockstep", warm=self._warm_caches)
        self.stats = LoopStats(deps.totals)
        self.step = 0
        self.status = "pending"
        self.reason = ""
        self.success: bool | None = None
        self.task_metrics: dict[str, float] = {}
        self.hands = CopilotHands(deps.open_copilot, deps.copilot_hz, cfg.copilot_stale_s, self.emit)
        self._trigger = arbiter.TriggerLatch(spec.trigger_release_ticks)
        self._trig_on = False
        self._had_vla = False
        self._pedals: Any = None
        self._capture: tuple[RobotState, int, Future[Mapping[str, np.ndarray]]] | None = None
        """An observation being captured: (state, step, frames so far)."""
        self._misses = deps.backend.deadline_misses
        lockstep = clock.mode == "lockstep"
        log_cameras = spec.cameras if spec.cameras is not None else cfg.log_cameras
        image_hz = spec.image_hz if spec.image_hz is not None else cfg.image_hz
        self.cameras = EpisodeCameras(
            deps.backend, deps.sink, (log_cameras, every(clock.control_hz, image_hz), cfg.log_image_size),
            (cfg.feedback_cameras, every(clock.control_hz, cfg.feedback_hz), cfg.feedback_image_size),
            wait_log=self.scheduler is not None and self.scheduler.lockstep, wait_operator=lockstep,
        )  # fmt: skip
        self._await_teleop = lockstep and spec.mode in ("teleop", "shared")
        self._teleop_seen = 0
        """The inbox version of the newest operator command a tick has used (lockstep teleop)."""
        self._operator: tuple[TeleopTargets | None, Pedals] = (None, Pedals())
        """Lockstep teleop: the targets and pedals this tick waited for (None: it waited in vain, hold)."""
        self._last_sent = np.zeros(emb.STATE_DIM, dtype=np.float32)
        self._last_state: RobotState | None = None
        self._stop = threading.Event()
        self._posted: deque[tuple[str, dict[str, Any]]] = deque()
        self._thread = threading.Thread(target=self._run, name=f"loop-{episode_id}", daemon=True)

    # --- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        self.status = "running"
        self._thread.start()

    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to end after the current tick."""
        if not self._stop.is_set():
            self.reason = reason
            self._stop.set()

    def join(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def active(self) -> bool:
        return self.status in ("pending", "running")

    def emit(self, kind: str, **fields: Any) -> None:
        """Log an event at the current step (loop thread only)."""
        self.stats.count_event(kind, fields)
        self.deps.sink.event(kind, self.step, fields)

    def post_event(self, kind: str, **fields: Any) -> None:
        """Log an event from another thread: the loop writes it at the start of its next tick."""
        self._posted.append((kind, fields))

    def _run(self) -> None:
        try:
            self._begin()
            while not self._stop.is_set() and self.step < self.spec.max_steps:
                if self._await_teleop:
                    self._await_operator()
                    if self._stop.is_set() and self._operator[0] is None:
                        break  # stopped while waiting for the operator: no tick of its own (nothing to log)
                self._tick()
                late = self.pacer.wait()
                if late:
                    self._overrun(late)
            if not self.reason:
                self.reason = "completed" if self.step >= self.spec.max_steps else "stopped"
            self.status = "completed" if self.reason == "completed" else "stopped"
        except Exception as exc:
            log.error("episode %s failed: %s", self.id, traceback.format_exc())
            self.status, self.reason = "failed", f"{type(exc).__name__}: {exc}"
            self.emit("fault", error=self.reason)
        finally:
            self._end()

    def _begin(self) -> None:
        with self.deps.backend_lock:
            self.deps.backend.begin_episode(self.spec.task)
            state = self.deps.backend.reset(self.spec.seed)
            self._warm_up()
            sim_state = self._sim_state()
        self._last_state = state
        self._last_sent = self.safety.hold(state.qpos)
        self.emit("start", spec=self.spec.to_dict(), backend=self.deps.backend.info(), dt=self.dt)
        self._teleop_seen = self.deps.teleop.version  # commands before the initial state answer no feedback of ours
        self._publish(-1, state, ("hold", "hold"), sim_state)
        if self.scheduler is not None:
            self.scheduler.start()
        elif self.spec.needs_vla:
            self.emit("vla_lost", error="no VLA client configured")
        self.stats.restart_clock()
        self.pacer.start()

    def _warm_up(self) -> None:
        """Render once before the first tick: a renderer's first frame (GL context, buffers) is slow."""
        if self.scheduler is not None:
            self.deps.backend.render(emb.VLA_CAMERAS, emb.IMAGE_HEIGHT, emb.IMAGE_WIDTH)
        self.cameras.warm_up(self._watched)

    @property
    def _watched(self) -> bool:
        """An operator streams: only then are its frames rendered and the privileged state read."""
        return self.deps.feedback is not None and self.deps.feedback.watched

    def _sim_state(self) -> bytes:
        return self.deps.backend.privileged_state() if self._watched else b""

    def _await_operator(self) -> None:
        """Lockstep teleop: before the tick, wait (wall time) for a command newer than the last one a tick used,
        up to ``lockstep_teleop_wait_s``; the tick runs on that command's targets, or holds when none came or the
        operator's stream is gone (at once then)."""
        inbox = self.deps.teleop
        t_end = time.monotonic() + self.cfg.lockstep_teleop_wait_s
        while True:  # short waits: a stop ends the wait at once
            version, targets, pedals = inbox.wait_newer(self._teleop_seen, min(t_end - time.monotonic(), 0.05))
            if targets is not None or inbox.link_down or self._stop.is_set() or time.monotonic() >= t_end:
                break
        self._teleop_seen, self._operator = version, (targets, pedals)

    def _end(self) -> None:
        while self._posted:
            kind, fields = self._posted.popleft()
            self.emit(kind, **fields)
        try:
            self.cameras.flush(wait_log=True)  # the frames of the last ticks are still being rendered
        except Exception as exc:
            log.warning("episode %s: last camera frames lost: %s", self.id, exc)
        self.hands.release_all()
        if self.scheduler is not None:
            self.scheduler.stop(timeout=0.5)
        try:
            with self.deps.backend_lock:
                self.task_metrics = self.deps.backend.task_metrics()
        except Exception as exc:  # a backend that cannot measure: no verdict
            log.warning("task metrics: %s", exc)
        self.success = task_info(self.spec.task).judge(self.task_metrics)
        self.emit("stop", status=self.status, reason=self.reason, steps=self.step, success=self.success,
                  task=self.task_metrics, summary=self.stats.summary())  # fmt: skip
        self.deps.sink.close()

    def _warm_caches(self) -> None:
        """Run the tick's pure parts on the last tick's values (no side effects): see ``pacing``."""
        st = self._last_state
        if st is None:
            return
        sent = self._last_sent
        RobotState(st.qpos, st.qvel, st.force, st.tactile, st.time)
        vla = self.buffer.action_for(self.step) if self.scheduler is not None else None
        arbiter.engaged_hands(self.spec.mode, self._trig_on, self.spec.copilot_hand, {})
        composed = arbiter.compose(self.spec.mode, sent, vla, None, {})
        self.safety.apply(composed.target, sent)
        self._record(st, sent, vla, composed, 0.0, "ok")  # built and dropped: the sink never sees it

    def _overrun(self, late_s: float) -> None:
        self.stats.overrun()
        if self.stats.should_log("overrun"):
            self.emit("overrun", late_ms=round(late_s * 1e3, 3), total=self.stats.overruns)

    # --- one tick -------------------------------------------------------------------------------

    def _tick(self) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        backend, step = self.deps.backend, self.step
        with self.deps.backend_lock:
            # e-stop and reset change under this lock with their event posted, so the tick that first obeys
            # one also logs it
            while self._posted:
                kind, fields = self._posted.popleft()
                self.emit(kind, **fields)
            state = backend.read_state()
            images = self._maybe_request(state, step)
            vla = self._vla_action(step)
            composed, trigger = self._decide(state, vla, step)
            if self.deps.estop.is_set():
                sent, flag = self.safety.hold(self._last_sent), "held"
                composed = arbiter.Composed(sent, ("hold", "hold"), "hold")
            else:
                sent, rep = self.safety.apply(composed.target, self._last_sent)
                flag = "held" if rep.held else ("clipped" if rep.clipped_position or rep.clipped_delta else "ok")
                if rep.held:
                    self.emit("safety_hold", reason=rep.reason)
            sent = np.asarray(backend.send_command(sent), dtype=np.float32)
            misses = backend.deadline_misses  # hardware: commands applied late by the robot
            if misses > self._misses:
                self._misses = misses
                if self.stats.should_log("deadline_miss"):
                    self.emit("deadline_miss", total=misses)
            sim_state = self._sim_state()
            self.cameras.tick(step, state.time, images, self._watched)
        if "copilot" in composed.hand_sources:  # the trigger label: c = 1 whoever engaged it, pedal or VLA
            trigger = 1.0
        self._last_sent, self._last_state = sent, state
        self._log_tick(state, sent, vla, composed, trigger, flag)
        self._publish(step, state, composed.hand_sources, sim_state)
        self.stats.tick(composed.hand_sources, self.hands.engaged, time.perf_counter() - t0, time.thread_time() - c0)
        self.step += 1

    def _maybe_request(self, state: RobotState, step: int) -> dict[str, np.ndarray]:
        """Capture and submit an observation when the scheduler wants one; return frames of *this* tick.

        The capture snapshots this tick's state and renders the VLA cameras off the loop thread
        (``backend.render_async``); the observation is submitted on the first tick its frames are ready,
        carrying the state and step of the capture tick, to which its chunk is aligned. Lockstep waits for
        the frames at once.
        """
        sch = self.scheduler
        if sch is None:
            return {}
        for kind, fields in sch.poll(step, self.buffer):
            self.emit(kind, **fields)
        if self._capture is None:
            if not sch.wants_observation(step, self.buffer):
                return {}
            frames = self.deps.backend.render_async(emb.VLA_CAMERAS, emb.IMAGE_HEIGHT, emb.IMAGE_WIDTH)
            self._capture = (state, step, frames)
        first, first_step, pending = self._capture
        if not (sch.lockstep or pending.done()):
            return {}
        self._capture = None
        images = dict(pending.result())
        obs = Observation(images, self.spec.instruction, first.qpos, first.force, first.tactile, first_step, first.time)
        sch.submit(obs, first_step, self.buffer.tail(first_step))
        if sch.lockstep:  # lockstep: wait for the answer now, it is placed `latency` ticks ahead
            for kind, fields in sch.poll(step, self.buffer):
                self.emit(kind, **fields)
        return images if first_step == step else {}

    def _vla_action(self, step: int) -> np.ndarray | None:
        if self.scheduler is None:
            return None
        vla = self.buffer.action_for(step) if self.scheduler.alive else None
        if (vla is not None) != self._had_vla:
            self._had_vla = vla is not None
            self.emit("chunk_resumed" if self._had_vla else "chunk_missing")
        return vla

    def _decide(self, state: RobotState, vla: np.ndarray | None, step: int) -> tuple[arbiter.Composed, float]:
        mode = self.spec.mode
        raw = float(vla[emb.TRIGGER]) if vla is not None else None
        self._trig_on = self._trigger.update(raw)
        # the trigger as the arbiter used it: c clipped to [0, 1], or the latched decision without a chunk
        trigger = min(max(raw, 0.0), 1.0) if raw is not None else float(self._trig_on)
        teleop: TeleopTargets | None = None
        pedals: Pedals | None = None
        if self._await_teleop:  # lockstep: the command this tick waited for, whatever its wall-clock age
            teleop, pedals = self._operator
        elif mode != "autonomous":
            teleop, pedals = self.deps.teleop.fresh(self.cfg.teleop_timeout_s)
        if pedals is not None and pedals != self._pedals:
            self._pedals = pedals
            self.emit("pedal", left=pedals.left, right=pedals.right, skill=pedals.skill, axis=pedals.axis)
        pressed = pedals.pressed() if pedals else {}
        engaged = arbiter.engaged_hands(mode, self._trig_on, self.spec.copilot_hand, pressed)
        skill, axis = self.spec.skill or DEFAULT_SKILL, self.spec.axis or DEFAULT_AXIS
        targets = self.hands.update(engaged, pedals, skill, axis, trigger, state, self._last_sent, step)
        return arbiter.compose(mode, self._last_sent, vla, teleop, targets), trigger

    def _record(self, state: RobotState, sent: np.ndarray, vla: np.ndarray | None, composed: arbiter.Composed,
                trigger: float, flag: str) -> TickRecord:  # fmt: skip
        command = np.empty(emb.ACTION_DIM, dtype=np.float32)
        command[: emb.STATE_DIM] = sent
        command[emb.TRIGGER] = trigger
        return TickRecord(
            self.step, state.time, time.time(), state.qpos, state.qvel, state.force, state.tactile, command,
            _NAN64 if vla is None else vla, composed.hand_sources, composed.arm_source, trigger, flag,
        )  # fmt: skip

    def _log_tick(self, state: RobotState, sent: np.ndarray, vla: np.ndarray | None, composed: arbiter.Composed,
                  trigger: float, flag: str) -> None:  # fmt: skip
        self.deps.sink.frame(self._record(state, sent, vla, composed, trigger, flag))

    def _publish(self, step: int, state: RobotState, hand_sources: tuple[str, str], sim_state: bytes) -> None:
        """One feedback to the operator: the tick's reading, who commanded the hands, the newest operator frames,
        the sim's state after the tick (step -1: the initial state)."""
        if self.deps.feedback is not None:
            self.deps.feedback.publish(Feedback(
                step, state.time, state.qpos, state.force, state.tactile, hand_sources, self.deps.teleop.seq,
                self.deps.estop.is_set(), self.cameras.operator_frames, self.id, sim_state,
            ))  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """Status for ``GET /v1/episodes/{id}``."""
        return {"id": self.id, "status": self.status, "reason": self.reason, "step": self.step,
                "success": self.success, "task": self.task_metrics, "copilot": self.hands.snapshot(),
                "spec": self.spec.to_dict(),
                "metrics": self.stats.summary(self.scheduler)}  # fmt: skip
