"""Robot backends behind one interface, registered by name: ``mujoco``, ``hardware``, ``null``."""

from services.robot_gateway.backends.base import ClockSpec, JointLimits, RobotBackend, RobotState
from services.robot_gateway.backends.options import BackendOptions
from services.robot_gateway.backends.registry import backend_names, backend_options, make_backend, register_backend

__all__ = [
    "BackendOptions",
    "ClockSpec",
    "JointLimits",
    "RobotBackend",
    "RobotState",
    "backend_names",
    "backend_options",
    "make_backend",
    "register_backend",
]
