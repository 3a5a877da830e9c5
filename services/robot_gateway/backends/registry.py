"""Backends register by name (STYLE §4); a typo gets the closest names."""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable
from typing import Any

from services.common.errors import NotFoundError
from services.robot_gateway.backends.base import RobotBackend

BackendFactory = Callable[..., RobotBackend]
_REGISTRY: dict[str, BackendFactory] = {}
# Built-in backends live in their own modules and are imported on first use (mujoco is heavy).
_BUILTIN: dict[str, str] = {
    "null": "services.robot_gateway.backends.null",
    "mujoco": "services.robot_gateway.backends.mujoco",
    "hardware": "services.robot_gateway.backends.hardware",
}


def register_backend(name: str) -> Callable[[BackendFactory], BackendFactory]:
    """Decorator: register a backend class or factory under ``name``."""

    def deco(factory: BackendFactory) -> BackendFactory:
        _REGISTRY[name] = factory
        return factory

    return deco


def backend_names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_BUILTIN))


def make_backend(name: str, **kwargs: Any) -> RobotBackend:
    """Build the backend registered as ``name`` with its keyword options."""
    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, backend_names(), n=3)
        raise NotFoundError(f"unknown backend {name!r}; did you mean {close}? (known: {backend_names()})")
    return _REGISTRY[name](**kwargs)
