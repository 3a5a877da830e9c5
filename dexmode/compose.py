"""Read docker-compose.yml into typed service specs: the single source of truth for `dexmode up`."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

COMPOSE_FILE = Path(__file__).resolve().parent.parent / "docker-compose.yml"
# ${VAR}, ${VAR-default}, ${VAR:-default}, ${VAR:?message}; innermost first, so defaults may nest
_VAR = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?-|:\?)(?P<arg>[^${}]*))?\}")


@dataclass(frozen=True)
class ServiceSpec:
    """One compose service as the local launcher sees it.

    Attributes:
        name: compose service name.
        command: argv, with ``${VAR:-default}`` already interpolated.
        environment: env vars, interpolated.
        depends_on: services that must be healthy first.
        healthcheck: argv of the healthcheck test (``CMD`` form), or empty.
        interval_s / retries / start_period_s: healthcheck timing.
        image: the image name (``redis*`` images are embedded locally).
    """

    name: str
    command: tuple[str, ...]
    environment: Mapping[str, str] = field(default_factory=dict)
    depends_on: tuple[str, ...] = ()
    healthcheck: tuple[str, ...] = ()
    interval_s: float = 2.0
    retries: int = 30
    start_period_s: float = 0.0
    image: str = ""

    @property
    def is_redis(self) -> bool:
        return self.image.startswith("redis")


def interpolate(text: str, env: Mapping[str, str], strict: bool = True) -> str:
    """Compose-style interpolation: ``${VAR}``, ``${VAR:-default}`` (defaults may nest), ``${VAR:?message}``.

    Raises:
        ValueError: a ``${VAR:?message}`` whose variable is unset or empty (``strict``; else it is empty).
    """

    def one(m: re.Match[str]) -> str:
        value = env.get(m["name"]) or ""
        if m["op"] == ":?" and not value and strict:
            raise ValueError(f"{m['name']}: {m['arg'] or 'required'}")
        return value or (m["arg"] or "" if m["op"] in ("-", ":-") else "")

    while True:  # innermost ${...} first; a substituted value is not interpolated again
        parts, last, changed = [], 0, False
        for m in _VAR.finditer(text):
            parts += [text[last : m.start()], one(m).replace("$", "\x00")]
            last, changed = m.end(), True
        text = "".join(parts) + text[last:]
        if not changed:
            return text.replace("\x00", "$")


def _duration(value: str | int | float | None, default: float) -> float:
    if value is None:
        return default
    if isinstance(value, int | float):
        return float(value)
    m = re.fullmatch(r"([0-9.]+)(ms|s|m)?", value.strip())
    if not m:
        raise ValueError(f"bad duration {value!r}")
    scale = {"ms": 1e-3, "s": 1.0, "m": 60.0, None: 1.0}[m[2]]
    return float(m[1]) * scale


def read_env_file(path: Path, required: bool = True) -> dict[str, str]:
    """``KEY=VALUE`` lines of an env file (compose's format, via python-dotenv); {} for a missing optional one."""
    from dotenv import dotenv_values

    if not path.is_file():
        if required:
            raise ValueError(f"env file {path} not found")
        return {}
    return {k: v for k, v in dotenv_values(path).items() if v is not None}


def _environment(svc: Mapping[str, Any], env: Mapping[str, str], base: Path, strict: bool = True) -> dict[str, str]:
    """A service's environment as compose builds it: its ``env_file`` s in order, then ``environment``.

    ``environment`` may be a mapping or a list of ``KEY=VALUE``; a bare ``KEY`` takes the caller's value.
    """
    out: dict[str, str] = {}
    files = svc.get("env_file") or []
    for item in [files] if isinstance(files, str | dict) else files:
        entry = {"path": item} if isinstance(item, str) else item
        out.update(read_env_file(base / interpolate(str(entry["path"]), env), bool(entry.get("required", True))))
    raw = svc.get("environment") or {}
    if isinstance(raw, list):
        pairs: list[tuple[str, Any]] = []
        for item in raw:
            key, sep, value = str(item).partition("=")
            if sep:
                pairs.append((key, value))
            elif key in env:
                pairs.append((key, env[key]))
        raw = dict(pairs)
    out.update({k: interpolate(str(v), env, strict) for k, v in raw.items() if v is not None})
    return out


def profiled_services(path: Path = COMPOSE_FILE) -> dict[str, tuple[str, ...]]:
    """The services that only run under a compose profile (``profiles: [...]``), with their profiles."""
    doc = yaml.safe_load(path.read_text())
    return {name: tuple(svc["profiles"]) for name, svc in doc["services"].items() if svc.get("profiles")}


def load_compose(
    path: Path = COMPOSE_FILE, env: Mapping[str, str] | None = None, profiles: Iterable[str] = ()
) -> dict[str, ServiceSpec]:
    """Parse the compose file into ``ServiceSpec`` s, in file order.

    Interpolation reads ``env`` (default: this process's environment) over the ``.env`` beside the file. As with
    ``docker compose``, a service with ``profiles:`` is left out unless one of them is in ``profiles``.
    """
    env = {**read_env_file(path.parent / ".env", required=False), **(os.environ if env is None else env)}
    doc = yaml.safe_load(path.read_text())
    wanted = set(profiles)
    specs: dict[str, ServiceSpec] = {}
    for name, svc in doc["services"].items():
        if svc.get("profiles") and wanted.isdisjoint(svc["profiles"]):
            continue
        cmd = svc.get("command", [])
        if isinstance(cmd, str):
            cmd = cmd.split()
        deps = svc.get("depends_on") or []
        hc = svc.get("healthcheck") or {}
        test = list(hc.get("test") or [])
        if test and test[0] in ("CMD", "CMD-SHELL"):
            test = test[1:] if test[0] == "CMD" else ["sh", "-c", " ".join(test[1:])]
        image = str(svc.get("image", ""))
        strict = not image.startswith("redis")  # a redis image is the embedded store locally: never run
        environment = _environment(svc, env, path.parent, strict)
        specs[name] = ServiceSpec(
            name=name,
            command=tuple(interpolate(str(c), env, strict) for c in cmd),
            environment=environment,
            depends_on=tuple(deps if isinstance(deps, list) else deps.keys()),
            healthcheck=tuple(interpolate(str(t), env) for t in test),
            interval_s=_duration(hc.get("interval"), 2.0),
            retries=int(hc.get("retries", 30)),
            start_period_s=_duration(hc.get("start_period"), 0.0),
            image=image,
        )
    return specs


def dependency_order(specs: Mapping[str, ServiceSpec]) -> list[str]:
    """Topological order of the services (dependencies first); raises on a cycle or unknown name."""
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name not in specs:
            raise ValueError(f"service {chain[-1]!r} depends on unknown service {name!r}")
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ValueError(f"dependency cycle: {' -> '.join(chain + (name,))}")
        state[name] = 1
        for dep in specs[name].depends_on:
            visit(dep, chain + (name,))
        state[name] = 2
        order.append(name)

    for name in specs:
        visit(name, (name,))
    return order


def localize(value: str, service_names: set[str] | Mapping[str, object]) -> str:
    """Rewrite other services' host names to loopback for local processes (``vla_server:50051`` → 127.0.0.1)."""
    for svc in service_names:
        value = re.sub(rf"(?:(?<=//)|(?<=@)|^){re.escape(svc)}(?=:\d)", "127.0.0.1", value)
    return value
