"""One ``RobotGatewayService.Teleop`` stream, client side: commands out at the operator's rate, feedback in per tick.

Built by :meth:`services.common.clients.robot.RobotGatewayClient.teleop`. A reader thread decodes every
``RobotFeedback`` into a :class:`~services.common.teleop.Feedback` as it arrives, so a slow caller never
stalls the stream: :meth:`TeleopStream.recv` returns them in order from a bounded buffer (the oldest are
dropped when it is full) and :meth:`TeleopStream.latest` the newest.
"""

from __future__ import annotations

import collections
import queue
import threading
from collections.abc import Iterator
from types import TracebackType

import grpc

from services.common.errors import ConflictError, DexmodeError, UnavailableError, ValidationError
from services.common.proto_gen.dexmode.v1 import robot_pb2, robot_pb2_grpc
from services.common.teleop import Feedback, TeleopCommand

_CLOSE = object()


def stream_error(err: grpc.RpcError) -> DexmodeError:
    """The domain error for a failed Teleop call, with the server's one-line details."""
    code = err.code() if hasattr(err, "code") else None
    details = err.details() if hasattr(err, "details") else str(err)
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return ValidationError("teleop", details or "invalid argument")
    if code == grpc.StatusCode.FAILED_PRECONDITION:  # another operator stream holds the robot
        return ConflictError(f"teleop refused: {details}")
    if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED):
        return UnavailableError(f"teleop {code.name}: {details}")
    return DexmodeError(f"teleop {code.name if code else 'UNKNOWN'}: {details}")


class TeleopStream:
    """A Teleop stream: :meth:`send` commands, :meth:`recv` feedback; :meth:`close` half-closes it.

    Args:
        stub: the gateway's ``RobotGatewayService`` stub.
        metadata: call metadata (the bearer token, when the gateway asks for one).
        timeout: deadline of the whole stream in seconds (None: none).
        buffer: how many unread feedback messages are kept (the oldest are dropped beyond it).
        decode_images: decode the camera frames into arrays (False: keep only their JPEG bytes, for a relay).
    """

    def __init__(
        self,
        stub: robot_pb2_grpc.RobotGatewayServiceStub,
        metadata: tuple[tuple[str, str], ...] = (),
        timeout: float | None = None,
        buffer: int = 256,
        decode_images: bool = True,
    ) -> None:
        self._decode_images = decode_images
        self._requests: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._cond = threading.Condition()
        self._unread: collections.deque[Feedback] = collections.deque(maxlen=buffer)
        self._latest: Feedback | None = None
        self._error: DexmodeError | None = None
        self._ended = False
        self._closed = False
        self.received = 0
        """Feedback messages received so far."""
        self._call = stub.Teleop(self._iter_requests(), metadata=metadata, timeout=timeout)
        self._reader = threading.Thread(target=self._read, name="teleop-feedback", daemon=True)
        self._reader.start()

    def _iter_requests(self) -> Iterator[robot_pb2.TeleopCommand]:
        while True:
            item = self._requests.get()
            if item is _CLOSE:
                return
            yield item  # type: ignore[misc]

    def _read(self) -> None:
        error: DexmodeError | None = None
        try:
            for msg in self._call:
                fb = Feedback.from_proto(msg, self._decode_images)
                with self._cond:
                    self._unread.append(fb)
                    self._latest, self.received = fb, self.received + 1
                    self._cond.notify_all()
        except grpc.RpcError as err:
            error = None if self._closed else stream_error(err)
        except DexmodeError as err:  # the gateway sent a message that does not decode
            error = err
            self._call.cancel()
        with self._cond:
            self._error, self._ended = error, True
            self._cond.notify_all()

    def send(self, cmd: TeleopCommand) -> None:
        """Queue one operator command; raises the stream's error once it has ended."""
        if self._closed or self._ended:
            raise self._error or UnavailableError("teleop stream is closed")
        self._requests.put(cmd.to_proto())

    def recv(self, timeout: float | None = None) -> Feedback:
        """The next unread feedback, oldest first; waits up to ``timeout`` s (UnavailableError after it).

        Once the stream has ended and every message is read, raises its error (ValidationError for a command
        the gateway refused) or UnavailableError.
        """
        with self._cond:
            self._cond.wait_for(lambda: self._unread or self._ended, timeout)
            if self._unread:
                return self._unread.popleft()
            if self._ended:
                raise self._error or UnavailableError("teleop stream ended")
        raise UnavailableError(f"no teleop feedback within {timeout}s")

    def latest(self) -> Feedback | None:
        """The newest feedback received (None before the first)."""
        with self._cond:
            return self._latest

    @property
    def alive(self) -> bool:
        """The stream has not ended (feedback may still come; an idle robot sends none)."""
        with self._cond:
            return not self._ended

    def wait(self, timeout: float | None = None) -> DexmodeError | None:
        """Wait until the stream has ended (or ``timeout`` s); returns its error, None when it ended cleanly."""
        self._reader.join(timeout)
        return self._error

    def close(self, timeout: float = 2.0) -> None:
        """Half-close: the gateway ends the stream after the commands already sent; cancels after ``timeout`` s."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(_CLOSE)
        self._reader.join(timeout)
        self._call.cancel()

    def __enter__(self) -> TeleopStream:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
