"""Requests whose bytes do not parse as the method's request message: INVALID_ARGUMENT, counted, logged rarely.

gRPC runs a handler's request deserializer before any interceptor code, and a parse failure there ends the
call UNKNOWN with an ERROR traceback per request. :func:`guard` wraps the deserializer so that a failure
returns an :class:`Undecodable` marker instead; the error interceptor answers the marker (or, in a request
stream, :class:`UndecodableRequest` raised by :func:`checked_stream`) with INVALID_ARGUMENT, and
:class:`UndecodableLog` writes one WARNING per period with the count, never a traceback.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from services.common.errors import DecodeError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Undecodable:
    """Stands for a request message whose bytes did not parse; ``error`` says why."""

    error: str


class UndecodableRequest(DecodeError):
    """A request message's bytes did not parse (INVALID_ARGUMENT)."""

    def __init__(self, error: str) -> None:
        super().__init__("request", f"bytes do not parse as the request message ({error})")


def guard(deserializer: Callable[[bytes], Any] | None) -> Callable[[bytes], Any] | None:
    """``deserializer`` returning :class:`Undecodable` instead of raising (None stays None: raw bytes)."""
    if deserializer is None:
        return None

    def parse(data: bytes) -> Any:
        try:
            return deserializer(data)
        except Exception as exc:  # protobuf's DecodeError, or anything a custom deserializer raises
            return Undecodable(f"{type(exc).__name__}: {exc}"[:200])

    return parse


def checked(request: Any) -> Any:
    """A unary request as parsed; raises :class:`UndecodableRequest` for the marker."""
    if isinstance(request, Undecodable):
        raise UndecodableRequest(request.error)
    return request


async def checked_stream(requests: AsyncIterator[Any]) -> AsyncIterator[Any]:
    """The request stream; an undecodable message raises :class:`UndecodableRequest` where the servicer reads it."""
    async for request in requests:
        yield checked(request)


class UndecodableLog:
    """Counts undecodable requests; logs the first at once, then at most one WARNING per ``period_s``.

    Args:
        period_s: the shortest time between two WARNING lines; each line carries the count since the last.
    """

    def __init__(self, period_s: float = 10.0) -> None:
        self.period_s = period_s
        self.total = 0
        """Undecodable requests seen since start."""
        self._unreported = 0
        self._next_report = -math.inf

    def record(self, method: str, exc: BaseException) -> None:
        self.total += 1
        self._unreported += 1
        now = time.monotonic()
        if now < self._next_report:
            return
        log.warning(
            "%d undecodable gRPC request(s) answered INVALID_ARGUMENT (latest %s: %s)",
            self._unreported,
            method,
            exc,
            extra={"count": self._unreported, "method": method, "period_s": self.period_s},
        )
        self._unreported, self._next_report = 0, now + self.period_s
