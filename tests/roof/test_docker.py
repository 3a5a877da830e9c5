"""The images, checked without a container engine: hadolint on every Dockerfile, and how each is layered."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILES = sorted((ROOT / "docker").glob("*.Dockerfile"))
HADOLINT = shutil.which("hadolint") or str(Path(sys.executable).with_name("hadolint"))


def test_there_is_a_dockerfile_per_built_service() -> None:
    assert {p.name for p in DOCKERFILES} == {
        f"{s}.Dockerfile" for s in ("vla_server", "copilot_server", "robot_gateway", "teleop_gateway")
    }


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.stem)
def test_hadolint_passes(path: Path) -> None:
    res = subprocess.run(
        [HADOLINT, "--config", str(ROOT / ".hadolint.yaml"), "--failure-threshold", "info", str(path)],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.stem)
def test_dependencies_from_the_lock_before_the_source_and_not_as_root(path: Path) -> None:
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lock = next(i for i, ln in enumerate(lines) if re.match(r"COPY requirements/[\w-]+\.lock ", ln))
    install = next(i for i, ln in enumerate(lines) if "--require-hashes" in ln)
    source = next(i for i, ln in enumerate(lines) if ln.startswith("COPY services"))
    assert lock < install < source, "the locked dependency layer must come before the source"
    assert (ROOT / lines[lock].split()[1]).is_file()
    assert lines[0].startswith("#") and any(ln.startswith("FROM python:3.11-slim") for ln in lines)
    users = [ln for ln in lines if ln.startswith("USER ")]
    assert users and users[-1] not in ("USER root", "USER 0")


def test_the_build_context_leaves_out_what_the_images_do_not_need() -> None:
    ignored = set((ROOT / ".dockerignore").read_text().split())
    assert {".git", ".venv", "out", "tests", ".env"} <= ignored
