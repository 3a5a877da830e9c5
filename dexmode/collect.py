"""``dexmode collect``: demonstrations through the whole real path, with a task's scripted expert as the operator.

    virtual operator --(device protocol, WebSocket)--> teleop gateway --(Teleop gRPC)--> robot gateway
        (teleop mode, lockstep sim) --> Redis episode log

The virtual operator is the task's expert (``sim/tasks``) acting on a *shadow* of the gateway's simulator: it
resets its own copy of the task with the episode's seed (so the expert's plan is the same), and after every tick
copies in the simulator state the robot gateway sends to privileged devices, so the expert reads exactly the
scene the robot is in. Its commands become device readings through the inverse of the teleop gateway's
retargeting (the identity calibration), so they cross calibration, retargeting, the robot's arbitration and its
safety layer like an operator's. In lockstep the robot takes one tick per command, so nothing is lost to
rendering. Episodes log the three VLA cameras at the control rate (training-ready).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from services.common import embodiment as emb
from services.common.errors import DexmodeError, UnavailableError, ValidationError

COLLECT_STATION = "virtual-operator"
COLLECT_DEVICE = "expert"
RECORD_CAMERAS = emb.VLA_CAMERAS
"""What a collection episode logs, at the control rate: the cameras the VLA trains on."""


@dataclass(frozen=True)
class Collected:
    """One collected episode, as ``--json`` prints it."""

    id: str
    seed: int
    success: bool
    progress: float
    steps: int


class VirtualOperator:
    """A task's expert speaking the device protocol to a teleop gateway (one WebSocket device).

    Args:
        teleop_url: the teleop gateway's base URL (``http://host:8090``); the device WebSocket is ``/v1/devices``.
        limits: the robot's joint limits ``(lower[63], upper[63])`` (the retargeting's, to invert it).
        token: the teleop gateway's token, if it has one.
        timeout_s: how long to wait for one tick's feedback.
    """

    def __init__(self, teleop_url: str, limits: tuple[Any, Any], token: str | None = None, timeout_s: float = 30.0):
        from websockets.sync.client import connect

        from services.teleop_gateway.calibration import Calibration
        from services.teleop_gateway.config import TeleopConfig
        from services.teleop_gateway.readings import decode_frame, encode_frame
        from services.teleop_gateway.retarget import Retargeter

        self._decode, self._encode = decode_frame, encode_frame
        ws_url = teleop_url.replace("http://", "ws://").replace("https://", "wss://").rstrip("/") + "/v1/devices"
        headers = {"authorization": f"Bearer {token}"} if token else None
        try:
            self._connection = connect(ws_url, additional_headers=headers, open_timeout=10, max_size=None)
            self.ws = self._connection.__enter__()
        except OSError as exc:
            raise UnavailableError(f"teleop gateway {ws_url} unreachable: {exc}") from None
        cfg = TeleopConfig.load()
        self.retarget = Retargeter(Calibration.identity(), limits[0], limits[1], neck_neutral=cfg.neck_neutral,
                                   torso=cfg.torso)  # fmt: skip
        self.timeout_s = timeout_s
        self.seq = 0
        self._send({"type": "hello", "station": COLLECT_STATION, "device": COLLECT_DEVICE, "operator": "",
                    "feedback": True, "images": False, "privileged": True})  # fmt: skip
        welcome = self._recv()
        if welcome.get("type") != "welcome":
            raise DexmodeError(f"teleop gateway refused the virtual operator: {welcome.get('error', welcome)}")

    def _send(self, msg: dict[str, Any]) -> None:
        self.ws.send(self._encode(msg))

    def _recv(self) -> dict[str, Any]:
        try:
            return dict(self._decode(self.ws.recv(timeout=self.timeout_s)))
        except TimeoutError:
            raise UnavailableError(f"no answer from the teleop gateway within {self.timeout_s}s") from None

    def feedback(self, episode: str, step: int | None = None, acked: int | None = None) -> dict[str, Any]:
        """The next feedback of ``episode`` at ``step`` (and acknowledging ``acked``); errors are raised."""
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            msg = self._recv()
            if msg.get("type") == "error":
                raise ValidationError("reading", str(msg.get("error")))
            if msg.get("type") != "feedback" or msg.get("episode") != episode:
                continue
            if (step is None or msg["step"] >= step) and (acked is None or msg["acked_seq"] >= acked):
                return msg
        raise UnavailableError(f"no feedback for episode {episode} step {step} within {self.timeout_s}s")

    def send(self, command: Any, t: float, copilot: bool = True) -> int:
        """Send one expert command (``sim.tasks.base.ExpertCommand``) as a device reading; returns its seq.

        ``copilot`` False sends the pedals released whatever the expert presses (its own finger targets rule).
        """
        from services.common.teleop import Pedals
        from services.teleop_gateway.readings import reading_to_message

        self.seq += 1
        pedals = command.pedals if copilot else Pedals(False, False, command.pedals.skill, command.pedals.axis)
        reading = self.retarget.to_reading(command.targets, self.seq, t, pedals)
        self._send(reading_to_message(reading))
        return self.seq

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def collect_episode(
    gateway: Any, operator: VirtualOperator, task: str, seed: int, copilot: bool = True, feedback: bool = True
) -> Collected:
    """One teleop episode of ``task`` from ``seed``, driven by the expert through the teleop gateway.

    ``copilot`` False keeps the pedals released (the expert's fingers instead of IMCopilot's). ``feedback`` False
    withholds the robot from the operator after the start: its shadow advances on its own commands (the expert
    acts on the world it predicts, as an operator without video, force or tactile feedback would), and it ends the
    episode when it believes the task done.
    """
    import numpy as np

    from services.common.tasks import task_info
    from services.robot_gateway.backends.mujoco import restore_state
    from sim.tasks import make_task
    from sim.tasks.base import joint_targets
    from sim.tasks.rollout import substeps

    info = task_info(task)
    shadow = make_task(task)
    if copilot and shadow.calls_copilot:
        from sim.tasks.peel_expert import ROBOT_COPILOT

        shadow = type(shadow)(copilot_target=ROBOT_COPILOT)  # its IMCopilot phases: the pedal, the robot's copilot
    shadow.reset(seed)
    expert = shadow.expert(seed)
    model, data = shadow.sim.model, shadow.sim.data
    body = {"task": task, "instruction": info.instructions[0] if info.instructions else task, "mode": "teleop",
            "seed": seed, "max_steps": info.max_steps, "cameras": list(RECORD_CAMERAS),
            "image_hz": float(emb.CONTROL_HZ)}  # fmt: skip
    eid = gateway.create_episode(body)["id"]
    settle = round(shadow.settle_s * emb.CONTROL_HZ)
    done_at: int | None = None
    try:
        fb = operator.feedback(eid, step=-1)
        restore_state(model, data, fb["sim_state"])  # the episode's initial state
        targets, k = np.array(data.ctrl[: emb.STATE_DIM], dtype=np.float32), substeps(shadow)
        step = 0
        while step < info.max_steps and (done_at is None or step < done_at + settle):
            state = shadow.sim.state()
            command = expert.act(state, step)
            seq = operator.send(command, float(state.time), copilot)
            fb = operator.feedback(eid, step=step, acked=seq)
            if feedback:
                restore_state(model, data, fb["sim_state"])  # the scene after the tick that obeyed the command
            else:
                targets = joint_targets(targets, command)
                shadow.sim.step(targets, k)  # the world the operator predicts
            shadow.update()
            step = int(fb["step"]) + 1  # the robot's tick count (a held tick would show here)
            if done_at is None and shadow.success():
                done_at = step
    finally:
        snap = gateway.stop_episode(eid)
    while snap.get("status") in ("pending", "running"):
        time.sleep(0.1)
        snap = gateway.get_episode(eid)
    metrics = {k: float(v) for k, v in (snap.get("task") or {}).items()}
    success = bool(snap.get("success"))
    return Collected(eid, seed, success, 1.0 if success else metrics.get("progress", 0.0), int(snap["step"]))


def run_collect(
    task: str, episodes: int, seed: int, gateway_url: str | None, teleop_url: str | None, log_dir: Path,
    progress_bar: bool = True, copilot: bool = True, feedback: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """Collect ``episodes`` from ``seed`` on; start the services from the compose file unless both URLs are given."""
    from tqdm import tqdm

    from dexmode.launcher import Launcher
    from services.common.clients.robot import RobotGatewayClient
    from services.common.tasks import task_info
    from sim.tasks import task_classes

    info = task_info(task)
    if task not in task_classes():
        raise ValidationError("--task", f"{task!r} has no physics or expert in sim/tasks (see `dexmode sim tasks`)")
    if (gateway_url is None) != (teleop_url is None):
        raise ValidationError("--gateway/--teleop", "give both (running services) or neither (start them)")
    t0 = time.perf_counter()
    launcher = None
    if gateway_url is None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        launcher = Launcher(only=["robot_gateway", "teleop_gateway"], log_dir=log_dir)
        launcher.env.update(ROBOT_SCENE=info.scene, DEXMODE_ROBOT_CLOCK="lockstep")
        launcher.start()
        gateway_url, teleop_url = "http://127.0.0.1:8080", "http://127.0.0.1:8090"
    assert teleop_url is not None
    try:
        with RobotGatewayClient(gateway_url, None) as gw:
            scene = gw.robot_state().get("scene")
            if scene is not None and scene != info.scene:
                raise ValidationError("--gateway", f"the gateway runs scene {scene!r}; {task} needs {info.scene!r}")
            limits = gw.limits()
            operator = VirtualOperator(teleop_url, (limits["lower"], limits["upper"]))
            try:
                results = [
                    collect_episode(gw, operator, task, s, copilot, feedback)
                    for s in tqdm(
                        range(seed, seed + episodes), desc=f"collect {task}", unit="episode", disable=not progress_bar
                    )  # fmt: skip
                ]
            finally:
                operator.close()
    finally:
        if launcher is not None:
            launcher.stop()
    n = max(len(results), 1)
    return {
        "task": task,
        "copilot": copilot,
        "feedback": feedback,
        "episodes": [{k: v for k, v in asdict(r).items()} for r in results],
        "success_rate": round(sum(r.success for r in results) / n, 4),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def _command() -> Any:
    import json

    import typer

    app = typer.Typer(help="Collect demonstrations with a task's scripted expert as the teleop operator.")

    @app.command("collect")
    def collect(
        task: str = typer.Option(..., help="a task with physics and an expert (dexmode sim tasks)"),
        episodes: int = typer.Option(1, min=1, help="how many episodes"),
        seed: int = typer.Option(0, min=0, help="the first episode's seed (then seed+1, ...)"),
        gateway: str = typer.Option(None, help="a running robot gateway's REST URL (with --teleop)"),
        teleop: str = typer.Option(None, help="a running teleop gateway's URL, e.g. http://127.0.0.1:8090"),
        copilot: bool = typer.Option(True, help="send the expert's pedal presses (IMCopilot takes the hand)"),
        feedback: bool = typer.Option(True, help="the operator sees the robot; --no-feedback: open loop after start"),
        as_json: bool = typer.Option(False, "--json"),
        out: Path = typer.Option(Path("out/collect"), help="where the services' logs go"),
    ) -> None:
        """N teleop episodes of TASK through the real path; each is logged (see `dexmode episodes list`)."""
        from dexmode.launcher import LaunchError
        from services.common.tasks import task_info

        try:
            task_info(task)
            report = run_collect(task, episodes, seed, gateway, teleop, out / "logs", True, copilot, feedback)
        except (DexmodeError, LaunchError, OSError) as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
        if as_json:
            typer.echo(json.dumps(report, indent=2))
        else:
            rate = report["success_rate"]
            ids = ", ".join(e["id"] for e in report["episodes"])
            typer.echo(f"{task}: {len(report['episodes'])} episodes, {rate:.0%} success, {report['wall_s']} s: {ids}")

    return app


app = _command()
