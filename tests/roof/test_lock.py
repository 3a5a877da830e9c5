"""requirements.lock pins what pyproject.toml asks for, and the environment is what the lock pins."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
LOCK = ROOT / "requirements.lock"
LOCKED_EXTRAS = ("sim", "vla", "copilot", "gateway", "teleop", "dataset", "dev")
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$")


def locked() -> dict[str, tuple[Version, str | None]]:
    """Canonical name -> (pinned version, marker) of every package in the lock."""
    pins: dict[str, tuple[Version, str | None]] = {}
    for line in LOCK.read_text().splitlines():
        if m := _PIN.match(line):
            pins[canonicalize_name(m.group(1))] = (Version(m.group(2)), m.group(3))
    return pins


def direct_requirements() -> list[Requirement]:
    """The project's dependencies and those of every locked extra (self-references excluded)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in LOCKED_EXTRAS:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return [r for r in reqs if canonicalize_name(r.name) != "dexmode"]


def test_every_direct_requirement_is_pinned_within_its_range() -> None:
    pins, env = locked(), default_environment()
    assert len(pins) > 50, "the lock parsed to almost nothing"
    for req in direct_requirements():
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in requirements.lock: run `make lock`"
        version = pins[name][0]
        assert req.specifier.contains(version, prereleases=True), (
            f"requirements.lock pins {req.name}=={version}, outside pyproject.toml's {req.specifier}: run `make lock`"
        )


def test_the_lock_names_no_direct_dependency_pyproject_dropped() -> None:
    direct = {canonicalize_name(r.name) for r in direct_requirements()}
    blocks = re.split(r"\n(?=[A-Za-z0-9])", LOCK.read_text())
    for block in blocks:
        if m := _PIN.match(block.splitlines()[0]):
            name = canonicalize_name(m.group(1))
            if "dexmode (pyproject.toml)" in block:
                assert name in direct, f"requirements.lock keeps {name} for pyproject.toml, which no longer asks for it"


def test_the_lock_has_hashes_and_the_cpu_torch() -> None:
    text = LOCK.read_text()
    pins = locked()
    assert text.count("--hash=sha256:") >= len(pins)
    assert str(pins["torch"][0]).endswith("+cpu")
    assert not any(name.startswith("nvidia-") for name in pins), "a CUDA build of torch crept into the lock"


@pytest.mark.parametrize("name", ["torch", "mujoco", "rsl-rl-lib", "grpcio", "protobuf", "numpy", "fastapi"])
def test_the_environment_is_the_lock(name: str) -> None:
    pinned = locked()[canonicalize_name(name)][0]
    assert Version(metadata.version(name)) == pinned, f"{name} {metadata.version(name)} installed, lock pins {pinned}"
