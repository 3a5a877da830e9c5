"""Domain errors shared by every service; servers map them to status codes in one place."""

from __future__ import annotations


class DexmodeError(Exception):
    """Base of every domain error."""


class DecodeError(DexmodeError, ValueError):
    """Bytes or a message on the wire could not be decoded; servers answer INVALID_ARGUMENT.

    The message always names the field and what was wrong with it.
    """

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class ValidationError(DexmodeError, ValueError):
    """A typed value was built with a wrong shape, dtype or non-finite entry (INVALID_ARGUMENT)."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class NotFoundError(DexmodeError, LookupError):
    """A named thing (episode, skill, preset) does not exist (NOT_FOUND / 404)."""


class ConflictError(DexmodeError):
    """The request conflicts with the current state, e.g. a second active episode (409)."""


class UnavailableError(DexmodeError):
    """A dependency (server, Redis, backend) cannot be reached right now (UNAVAILABLE / 503)."""
