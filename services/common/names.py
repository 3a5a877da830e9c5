"""Name lookups in the registries (presets, tasks, skills, backends, scenes): one helper, one error type."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import TypeVar

from services.common.errors import ValidationError

T = TypeVar("T")


class UnknownNameError(ValidationError, KeyError):
    """A name that no registry entry has (INVALID_ARGUMENT / 422); the message offers the closest names.

    Attributes:
        kind: what was looked up (``task``, ``skill``, ``backend``, ...); also the error's field.
        name: the name asked for.
        known: every name the registry has.
    """

    def __init__(self, kind: str, name: str, known: Iterable[str], cutoff: float = 0.6) -> None:
        self.kind, self.name, self.known = kind, name, sorted(known)
        close = difflib.get_close_matches(name, self.known, n=3, cutoff=cutoff)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        super().__init__(kind, f"unknown {kind} {name!r}; {hint}(known: {', '.join(self.known)})")

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def lookup(registry: Mapping[str, T], name: str, kind: str, cutoff: float = 0.6) -> T:
    """``registry[name]``, or :class:`UnknownNameError` naming the closest entries."""
    try:
        return registry[name]
    except KeyError:
        raise UnknownNameError(kind, name, registry, cutoff) from None


def check_name(name: str, known: Iterable[str], kind: str, cutoff: float = 0.6) -> str:
    """``name`` when it is among ``known``, else :class:`UnknownNameError`."""
    known = list(known)
    if name not in known:
        raise UnknownNameError(kind, name, known, cutoff)
    return name
