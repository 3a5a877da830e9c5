"""The task registry's physics half (DESIGN §11): one :class:`~sim.tasks.base.SimTask` class per task file.

    from sim.tasks import make_task, task_names
    task = make_task("tabletop_pick")        # a SimTask on a new Simulator of its scene
    task.reset(seed=0); task.success(); task.progress(); task.metrics()

A task file in ``sim/tasks/`` decorates its class with :func:`register_task`; the registry imports every module
of this package on first use, so a new file is found without being named anywhere else. The metadata half is
``services.common.tasks.TASKS``: every registered class has an entry there, and every entry has a class unless
it is in :data:`WITHOUT_PHYSICS`.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import TYPE_CHECKING, TypeVar

from services.common.names import lookup
from services.common.tasks import TASKS

if TYPE_CHECKING:
    from sim.simulator import Simulator
    from sim.tasks.base import SimTask

T = TypeVar("T", bound="type[SimTask]")

WITHOUT_PHYSICS: frozenset[str] = frozenset({"idle", "inhand_rotate", "tabletop_pick_left", "tabletop_rotate"})
"""``TASKS`` entries with no class here: ``idle`` has nothing to do or judge; ``inhand_rotate`` is the in-hand
RL env's task (``sim/envs``, trained rather than scripted); the left-hand pick and the tabletop rotation have no
scripted expert yet."""

_REGISTRY: dict[str, type[SimTask]] = {}
_LOADED = False


def register_task(cls: T) -> T:
    """Class decorator: register a :class:`SimTask` subclass under its ``name``.

    The name should be a ``TASKS`` entry (``tests/sim/test_tasks.py`` checks both halves agree); it is not
    enforced here, so a task file can land before or after its ``TaskInfo``.
    """
    name = cls.name
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"task {name!r} is registered twice ({_REGISTRY[name].__qualname__}, {cls.__qualname__})")
    _REGISTRY[name] = cls
    return cls


def _load() -> None:
    """Import every module of this package once, so each task file's decorator has run."""
    global _LOADED
    if _LOADED:
        return
    for mod in pkgutil.iter_modules(__path__):
        if not mod.name.startswith("_"):
            importlib.import_module(f"{__name__}.{mod.name}")
    _LOADED = True


def registered() -> dict[str, type[SimTask]]:
    """Every registered task class by name, with or without a ``TaskInfo`` (what the consistency test reads)."""
    _load()
    return dict(_REGISTRY)


def task_classes() -> dict[str, type[SimTask]]:
    """The registered task classes that have a ``TaskInfo``, by name, in ``TASKS`` order."""
    _load()
    return {n: _REGISTRY[n] for n in TASKS if n in _REGISTRY}


def task_names() -> tuple[str, ...]:
    """The names of the tasks with physics and a ``TaskInfo``, in ``TASKS`` order."""
    return tuple(task_classes())


def task_class(name: str) -> type[SimTask]:
    """A task's class; an unknown name is :class:`~services.common.names.UnknownNameError` naming the known."""
    return lookup(task_classes(), name, "sim task")


def make_task(name: str, sim: Simulator | None = None) -> SimTask:
    """A task instance on ``sim`` (default: a new simulator on the task's scene)."""
    return task_class(name)(sim)


__all__ = ["WITHOUT_PHYSICS", "make_task", "register_task", "registered", "task_class", "task_classes", "task_names"]
