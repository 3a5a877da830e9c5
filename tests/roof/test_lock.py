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
LOCKED_EXTRAS = ("sim", "vla", "copilot", "gateway", "teleop", "dataset", "viewer", "dev")
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$")


IMAGE_LOCKS = {
    "requirements/gateway.lock": ("gateway",),
    "requirements/copilot.lock": ("copilot",),
    "requirements/teleop.lock": ("teleop",),
    "requirements/vla-cuda.lock": ("vla",),
}
"""Each image's lock and the extras it was compiled for (``make lock``)."""
ALL_LOCKS = {"requirements.lock": LOCKED_EXTRAS, **IMAGE_LOCKS}


def locked(path: Path = LOCK) -> dict[str, tuple[Version, str | None]]:
    """Canonical name -> (pinned version, marker) of every package in a lock."""
    pins: dict[str, tuple[Version, str | None]] = {}
    for line in path.read_text().splitlines():
        if m := _PIN.match(line):
            pins[canonicalize_name(m.group(1))] = (Version(m.group(2)), m.group(3))
    return pins


def direct_requirements(extras: tuple[str, ...] = LOCKED_EXTRAS) -> list[Requirement]:
    """The project's dependencies and those of ``extras`` (self-references excluded)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in extras:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return [r for r in reqs if canonicalize_name(r.name) != "dexmode"]


@pytest.mark.parametrize("lock", sorted(ALL_LOCKS))
def test_every_direct_requirement_is_pinned_within_its_range(lock: str) -> None:
    pins, env = locked(ROOT / lock), default_environment()
    assert len(pins) > 20, f"{lock} parsed to almost nothing"
    for req in direct_requirements(ALL_LOCKS[lock]):
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in {lock}: run `make lock`"
        version = pins[name][0]
        assert req.specifier.contains(version, prereleases=True), (
            f"{lock} pins {req.name}=={version}, outside pyproject.toml's {req.specifier}: run `make lock`"
        )


@pytest.mark.parametrize("lock", sorted(ALL_LOCKS))
def test_the_lock_names_no_direct_dependency_pyproject_dropped(lock: str) -> None:
    direct = {canonicalize_name(r.name) for r in direct_requirements(ALL_LOCKS[lock])}
    blocks = re.split(r"\n(?=[A-Za-z0-9])", (ROOT / lock).read_text())
    for block in blocks:
        if m := _PIN.match(block.splitlines()[0]):
            name = canonicalize_name(m.group(1))
            if "dexmode (pyproject.toml)" in block:
                assert name in direct, f"{lock} keeps {name} for pyproject.toml, which no longer asks for it"


def test_the_images_share_the_development_pins() -> None:
    dev = locked()
    for lock in IMAGE_LOCKS:
        for name, (version, _) in locked(ROOT / lock).items():
            if name in dev and name != "torch":
                assert version == dev[name][0], f"{lock} pins {name}=={version}, requirements.lock {dev[name][0]}"
    assert "torch" not in locked(ROOT / "requirements/gateway.lock")  # the gateway carries no torch
    assert str(locked(ROOT / "requirements/copilot.lock")["torch"][0]).endswith("+cpu")
    cuda = locked(ROOT / "requirements/vla-cuda.lock")
    assert not str(cuda["torch"][0]).endswith("+cpu") and any(n.startswith("nvidia-") for n in cuda)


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
