"""Structured logs: one JSON object per line, with any ``extra={...}`` fields of the record.

Every DexMoDE service logs this way when ``DEXMODE_LOG_FORMAT=json``: the keys ``ts``, ``level``,
``service``, ``logger``, ``msg``, then the record's extras, and ``request_id`` while a call's id is bound
(:func:`services.common.net.request_id_scope`; the gRPC servers bind the received ``x-request-id``).
"""

from __future__ import annotations

import json
import logging
import sys
from typing import Any

from services.common.net import current_request_id

_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, service, logger, msg, any ``extra={...}`` fields, the request id."""

    def __init__(self, service: str = "") -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "service": self.service,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STD_ATTRS and not key.startswith("_"):
                out[key] = value
        request_id = current_request_id()  # formatted on the logging thread, inside the call that logged
        if request_id is not None:
            out.setdefault("request_id", request_id)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_json_logging(service: str, level: str | int = "INFO", stream: Any = None) -> None:
    """Route the root logger to one JSON line per record on ``stream`` (stderr by default)."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level if isinstance(level, int) else level.upper())
