"""``dexmode teleop calibrate`` and ``dexmode teleop record``: an operator's calibration from a device stream.

The stream is a recording (``--recording FILE``: consecutive msgpack frames, or JSON lines, each a PROTOCOL
``reading`` map on one clock; ``hello`` maps are skipped) or live (``--listen HOST:PORT``): the command is then
a tiny device endpoint, ``ws://HOST:PORT/v1/devices``, speaking the device protocol, stamps every reading with
its arrival time and prompts the operator through the phases with a countdown on stderr.

    dexmode teleop record --listen 0.0.0.0:8091 --seconds 20 --out alice.msgpack
    dexmode teleop calibrate --operator alice --recording alice.msgpack
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from services.common.errors import DexmodeError, ValidationError

if TYPE_CHECKING:
    from services.teleop_gateway.readings import Reading
    from services.teleop_gateway.solve import Phases

app = typer.Typer(pretty_exceptions_show_locals=False, help="Calibrate an operator's devices.", no_args_is_help=True)
record_app = typer.Typer(pretty_exceptions_show_locals=False, help="Record a device stream.", no_args_is_help=True)

DEVICES_PATH = "/v1/devices"
PROMPTS = {
    "neutral": "NEUTRAL: arms hanging, palms toward the body, thumbs forward (arm joints at 0); look straight ahead",
    "reference": "REFERENCE: hold the reference pose (the jig; left arm {left} rad, the right its mirror); keep still",
    "range": "RANGE: open both hands wide, make fists, spread the fingers; repeat until the end",
}


@app.command("calibrate")
def calibrate(
    operator: Annotated[str, typer.Option("--operator", help="Whose calibration (the file is <operator>.json).")],
    recording: Annotated[Path | None, typer.Option("--recording", help="A recorded device stream.")] = None,
    listen: Annotated[str | None, typer.Option("--listen", help="Live: be the device endpoint on HOST:PORT.")] = None,
    devices: Annotated[int, typer.Option(help="Live: how many devices must stream before the phases start.")] = 1,
    wait_s: Annotated[float, typer.Option(help="Live: how long to wait for them.")] = 60.0,
    neutral_s: Annotated[float, typer.Option(help="The NEUTRAL window (s).")] = 3.0,
    reference_s: Annotated[float, typer.Option(help="The REFERENCE window (s).")] = 3.0,
    range_s: Annotated[float, typer.Option(help="The glove RANGE window (s).")] = 8.0,
    settle_s: Annotated[float, typer.Option(help="The skipped start of each window (s).")] = 1.0,
    filter_hz: Annotated[float, typer.Option(help="The hand filter's cutoff (Hz; 0: off).")] = 8.0,
    out: Annotated[Path | None, typer.Option(help="Where to write it (default: the calibration directory).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the calibration as JSON.")] = False,
) -> None:
    """Solve an operator's calibration (arm offset/sign/scale, glove min/max, head neutral) and write it."""
    from services.teleop_gateway.calibration import calibration_path
    from services.teleop_gateway.solve import Phases, solve

    try:
        if (recording is None) == (listen is None):
            raise DexmodeError("give --recording FILE or --listen HOST:PORT (one of them)")
        phases = Phases(neutral_s, reference_s, range_s, settle_s)
        path = out or calibration_path(operator)
        readings = read_recording(recording) if recording else _live(listen or "", devices, wait_s, phases)
        try:
            cal = solve(readings, phases, operator=operator, filter_hz=filter_hz)
        except ValidationError as exc:
            raise ValidationError(str(recording or listen), str(exc)) from None
        cal.save(path)
    except (DexmodeError, OSError) as exc:
        _fail(exc)
    parts = _solved(readings)
    if as_json:
        typer.echo(json.dumps({"path": str(path), "readings": len(readings), "solved": parts, **cal.to_dict()}))
        return
    typer.echo(f"wrote {path}: {', '.join(parts)} from {len(readings)} readings")


@record_app.command("record")
def record(
    listen: Annotated[str, typer.Option("--listen", help="Be the device endpoint on HOST:PORT.")],
    seconds: Annotated[float, typer.Option("--seconds", help="How long to record once the devices stream.")],
    out: Annotated[Path, typer.Option("--out", help="The recording (msgpack frames).")],
    devices: Annotated[int, typer.Option(help="How many devices must stream before recording starts.")] = 1,
    wait_s: Annotated[float, typer.Option(help="How long to wait for them.")] = 60.0,
) -> None:
    """Record a device stream to a file (one clock: each reading's arrival time) for ``teleop calibrate``."""
    from services.teleop_gateway.readings import encode_frame, reading_to_message

    try:
        with _listening(listen, devices, wait_s) as tap:
            _countdown(f"RECORDING {seconds:g} s", tap.begin() + seconds)
        readings = tap.readings
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(b"".join(encode_frame(reading_to_message(r)) for r in readings))
    except (DexmodeError, OSError) as exc:
        _fail(exc)
    typer.echo(f"wrote {out}: {len(readings)} readings")


# --- recordings -------------------------------------------------------------------------------------------------


def read_recording(path: Path) -> list[Reading]:
    """The readings of a recorded stream (msgpack frames, or JSON lines), checked as the gateway checks them.

    Raises:
        ValidationError: the file is unreadable, truncated, or a frame is not a valid message; one line naming
            the path and the frame.
    """
    from services.teleop_gateway.readings import Reading, SeqGuard, parse_message

    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValidationError(str(path), f"cannot read the recording ({exc.strerror or exc})") from None
    guard, readings = SeqGuard(), []
    for i, obj in enumerate(_json_lines(path, data) if data.lstrip()[:1] == b"{" else _frames(path, data)):
        try:
            msg = parse_message(obj)
            if isinstance(msg, Reading):
                guard.check(msg.seq)
                readings.append(msg)
        except DexmodeError as exc:
            raise ValidationError(str(path), f"frame {i}: {exc}") from None
    return readings


def _frames(path: Path, data: bytes) -> list[Any]:
    import msgpack

    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    frames: list[Any] = []
    try:
        frames.extend(unpacker)
    except (ValueError, msgpack.UnpackException) as exc:
        raise ValidationError(str(path), f"frame {len(frames)}: not msgpack ({exc})") from None
    if unpacker.tell() != len(data):
        raise ValidationError(str(path), f"truncated after frame {len(frames)} (byte {unpacker.tell()} of {len(data)})")
    return frames


def _json_lines(path: Path, data: bytes) -> list[Any]:

    frames = []
    for n, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        if line.strip():
            try:
                frames.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValidationError(str(path), f"line {n}: not JSON ({exc.msg})") from None
    return frames


def _solved(readings: list[Reading]) -> list[str]:
    """What a stream calibrates: ``arm.left`` … ``head``, in that order."""
    groups = [f"{g}.{s}" for g in ("arm", "glove") for s in ("left", "right")]
    seen = {f"{g}.{s}" for r in readings for g in ("arm", "glove") for s in getattr(r, g)}
    return [g for g in groups if g in seen] + (["head"] if any(r.head is not None for r in readings) else [])


# --- live: a tiny device endpoint -----------------------------------------------------------------------------


class DeviceTap:
    """Devices connect to ``ws://HOST:PORT/v1/devices``, say ``hello`` and stream readings (PROTOCOL.md).

    Readings are checked as the gateway checks them (an ``error`` answers a bad one) and, once :meth:`begin` is
    called, kept on one clock: ``t`` = seconds since :meth:`begin` at arrival, ``seq`` renumbered.

    Attributes:
        readings: the kept readings, in arrival order.
        streaming: the devices (``station/device``) that have sent a valid reading.
        started: when :meth:`begin` was called (``time.monotonic``), or None.
    """

    def __init__(self, host: str, port: int) -> None:
        from websockets.sync.server import serve

        self._server = serve(self._handle, host, port, process_request=_route, compression=None)
        self._thread = threading.Thread(target=self._server.serve_forever, name="device-tap", daemon=True)
        self._lock = threading.Lock()
        self.readings: list[Reading] = []
        self.streaming: set[str] = set()
        self.started: float | None = None
        self._connected: set[str] = set()

    @property
    def url(self) -> str:
        host, port = self._server.socket.getsockname()[:2]
        return f"ws://{host}:{port}{DEVICES_PATH}"

    def start(self) -> None:
        self._thread.start()

    def begin(self) -> float:
        """Keep readings from now on; their ``t`` counts from now (returned, ``time.monotonic``)."""
        with self._lock:
            self.started = time.monotonic()
            return self.started

    def close(self) -> None:
        """Stop: close every device's connection and the endpoint."""
        self._server.shutdown()
        self._thread.join(timeout=5)

    def wait_for(self, devices: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while len(self.streaming) < devices:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def _handle(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        from services.teleop_gateway.readings import encode_frame

        name = None
        try:
            hello = self._hello(conn)
            if hello is None:
                return
            with self._lock:
                if f"{hello.station}/{hello.device}" not in self._connected:
                    name = f"{hello.station}/{hello.device}"
                    self._connected.add(name)
            if name is None:
                conn.send(encode_frame(_error(None, f"device {hello.device!r} is already connected", 409)))
                conn.close(4409, "device already connected")
                return
            conn.send(encode_frame(_welcome(hello)))
            self._stream(conn, name)
        except ConnectionClosed:
            pass
        finally:
            if name is not None:
                with self._lock:
                    self._connected.discard(name)

    def _hello(self, conn: Any) -> Any:
        from services.teleop_gateway.readings import Hello, decode_frame, encode_frame, parse_message

        data = conn.recv()
        try:
            if isinstance(data, str):
                raise DexmodeError("text frames are refused; send binary msgpack frames")
            hello = parse_message(decode_frame(data))
            if not isinstance(hello, Hello):
                raise DexmodeError("the first message must be a hello")
        except DexmodeError as exc:
            conn.send(encode_frame(_error(None, str(exc))))
            conn.close(1008, "expected a hello")
            return None
        return hello

    def _stream(self, conn: Any, name: str) -> None:
        from services.teleop_gateway.readings import Reading, SeqGuard, decode_frame, encode_frame, parse_message

        guard = SeqGuard()
        for data in conn:
            arrived = time.monotonic()
            seq = None
            try:
                if isinstance(data, str):
                    raise DexmodeError("text frames are refused; send binary msgpack frames")
                obj = decode_frame(data)
                seq = obj.get("seq") if isinstance(obj.get("seq"), int) else None
                msg = parse_message(obj)
                if not isinstance(msg, Reading):
                    raise DexmodeError("hello was already sent; expected a reading")
                guard.check(msg.seq)
            except DexmodeError as exc:
                conn.send(encode_frame(_error(seq, str(exc))))
                continue
            with self._lock:
                self.streaming.add(name)
                if self.started is not None:
                    t = arrived - self.started
                    self.readings.append(dataclasses.replace(msg, seq=len(self.readings), t=t))


def _route(conn: Any, request: Any) -> Any:
    """Only ``/v1/devices`` is a device endpoint."""
    if request.path.split("?")[0] != DEVICES_PATH:
        return conn.respond(404, f"the device endpoint is {DEVICES_PATH}\n")
    return None


def _welcome(hello: Any) -> dict[str, Any]:
    return {"type": "welcome", "station": hello.station, "device": hello.device, "operator": hello.operator,
            "calibration": "recording", "link": "down"}  # fmt: skip


def _error(seq: int | None, error: str, code: int = 400) -> dict[str, Any]:
    return {"type": "error", "seq": -1 if seq is None else seq, "code": code, "error": " ".join(error.split())}


@contextlib.contextmanager
def _listening(listen: str, devices: int, wait_s: float) -> Iterator[DeviceTap]:
    """A started :class:`DeviceTap` once ``devices`` devices stream to it; closed on the way out."""

    host, port = _host_port(listen)
    try:
        tap = DeviceTap(host, port)
    except ImportError:
        raise DexmodeError("live mode needs the websockets package (pip install 'dexmode[teleop]')") from None
    tap.start()
    try:
        _say(f"listening on {tap.url}; waiting for {devices} device(s) to stream")
        if not tap.wait_for(devices, wait_s):
            raise DexmodeError(f"{len(tap.streaming)} of {devices} device(s) streamed to {tap.url} within {wait_s:g} s")
        yield tap
    finally:
        tap.close()


def _live(listen: str, devices: int, wait_s: float, phases: Phases) -> list[Reading]:
    """Prompt the operator through the phases while the devices stream; the readings on the tap's clock."""
    from services.teleop_gateway.solve import PHASES, REFERENCE_LEFT_ARM

    left = " ".join(f"{q:g}" for q in REFERENCE_LEFT_ARM)
    with _listening(listen, devices, wait_s) as tap:
        end = tap.begin()
        for phase in PHASES:
            end += getattr(phases, f"{phase}_s")
            _countdown(PROMPTS[phase].format(left=left), end)
    return tap.readings


def _countdown(prompt: str, end: float) -> None:
    """Say ``prompt``, then the seconds left once a second, until ``end`` (``time.monotonic``)."""
    _say(f"{prompt} ({end - time.monotonic():.0f} s)")
    while (left := end - time.monotonic()) > 0:
        typer.echo(f"  {left:.0f} s", err=True)
        time.sleep(min(1.0, left))


def _host_port(listen: str) -> tuple[str, int]:

    host, _, port = listen.rpartition(":")
    if not host or not port.isdigit() or int(port) > 65535:
        raise DexmodeError(f"--listen: expected HOST:PORT, got {listen!r}")
    return host.strip("[]"), int(port)


def _say(text: str) -> None:
    typer.echo(text, err=True)


def _fail(exc: BaseException) -> None:
    typer.secho(f"error: {' '.join(str(exc).split())}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)
