"""The gateway runs without torch (DESIGN §1): every module imports, and a loop runs, with torch blocked."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = """
import importlib, pkgutil, sys
sys.modules["torch"] = None  # any `import torch` now raises ImportError
import services.robot_gateway as pkg
names = [m.name for m in pkgutil.walk_packages(pkg.__path__, "services.robot_gateway.")]
for name in names:
    importlib.import_module(name)
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.loop import ControlLoop, LoopDeps
from services.robot_gateway.sinks import MemorySink
b = make_backend("null")
b.connect()
loop = ControlLoop("nt", EpisodeSpec("idle", mode="teleop", max_steps=20), GatewayConfig(), LoopDeps(b, MemorySink()))
loop.start()
assert loop.join(10) and loop.status == "completed", loop.reason
print(len(names), "modules")
"""


def test_gateway_package_imports_and_runs_without_torch() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "modules" in out.stdout


NO_MUJOCO = """
import importlib, pkgutil, sys
sys.modules["torch"] = None
sys.modules["mujoco"] = None  # the sim is the mujoco backend's alone
import services.robot_gateway as pkg
names = [m.name for m in pkgutil.walk_packages(pkg.__path__, "services.robot_gateway.")]
for name in names:
    if name != "services.robot_gateway.backends.mujoco":
        importlib.import_module(name)
from services.robot_gateway.backends import backend_options, make_backend
from services.robot_gateway.config import GatewayConfig
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.api import create_app
assert backend_options("mujoco").scene == "tabletop"  # a backend's options load without the backend
core = GatewayCore(GatewayConfig(backend="null"), make_backend("null"))
create_app(core)
print("ok", len(names))
"""


def test_gateway_imports_neither_torch_nor_mujoco_outside_the_mujoco_backend() -> None:
    out = subprocess.run([sys.executable, "-c", NO_MUJOCO], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok")
