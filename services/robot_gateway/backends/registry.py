"""Backends register by name with their options (STYLE §4); a typo gets the closest names.

opts = backend_options("mujoco", scene="tabletop")     # flags, then DEXMODE_ROBOT_MUJOCO_*, then defaults
backend = make_backend("mujoco", opts, control_hz=50.0)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from services.common.names import UnknownNameError
from services.robot_gateway.backends.base import RobotBackend
from services.robot_gateway.backends.options import BackendOptions, HardwareOptions, MujocoOptions, NullOptions

BackendFactory = Callable[..., RobotBackend]


@dataclass(frozen=True)
class BackendEntry:
    """A registered backend: its factory (loaded on first use) and its options model."""

    options: type[BackendOptions]
    module: str = ""
    """Module whose import registers the factory (built-ins load lazily: mujoco is heavy)."""
    factory: BackendFactory | None = None


_REGISTRY: dict[str, BackendEntry] = {
    "null": BackendEntry(NullOptions, "services.robot_gateway.backends.null"),
    "mujoco": BackendEntry(MujocoOptions, "services.robot_gateway.backends.mujoco"),
    "hardware": BackendEntry(HardwareOptions, "services.robot_gateway.backends.hardware"),
}


def register_backend(
    name: str, options: type[BackendOptions] | None = None
) -> Callable[[BackendFactory], BackendFactory]:
    """Decorator: register a backend class or factory under ``name`` (a built-in keeps its options model)."""

    def deco(factory: BackendFactory) -> BackendFactory:
        known = _REGISTRY.get(name)
        opts = options or (known.options if known else BackendOptions)
        _REGISTRY[name] = BackendEntry(opts, known.module if known else "", factory)
        return factory

    return deco


def backend_names() -> list[str]:
    return sorted(_REGISTRY)


def _entry(name: str) -> BackendEntry:
    if name not in _REGISTRY:
        raise UnknownNameError("backend", name, _REGISTRY)
    entry = _REGISTRY[name]
    if entry.factory is None:
        importlib.import_module(entry.module)
        entry = _REGISTRY[name]
    return entry


def backend_options(name: str, **flags: Any) -> BackendOptions:
    """The options of backend ``name`` from flags (None = not given), its env vars and its defaults."""
    if name not in _REGISTRY:
        raise UnknownNameError("backend", name, _REGISTRY)
    return _REGISTRY[name].options.load(**flags)


def make_backend(name: str, options: BackendOptions | None = None, **kwargs: Any) -> RobotBackend:
    """Build backend ``name`` from its options (default: :func:`backend_options`) plus keyword options.

    ``kwargs`` are what every backend takes (``control_hz``) or options given directly by a caller.
    """
    entry = _entry(name)
    opts = options if options is not None else entry.options.load()
    assert entry.factory is not None
    return entry.factory(**{**opts.kwargs(), **kwargs})
