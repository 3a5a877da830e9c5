"""`dexmode up`: run the services of docker-compose.yml as local processes, in dependency order.

Same commands and environment as the containers, with two local rules: other services' host names
resolve to 127.0.0.1, and a ``redis*`` image becomes the embedded store
(``services.common.store``) unless ``REDIS_URL`` is set.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dexmode.compose import COMPOSE_FILE, ServiceSpec, dependency_order, load_compose, localize, profiled_services

log = logging.getLogger("dexmode.up")


class LaunchError(RuntimeError):
    """A service failed to start or to become healthy."""


@dataclass
class _Running:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes] | None
    log_path: Path | None
    embedded: Any = None


def _resolve_argv(argv: Iterable[str], names: Mapping[str, object]) -> list[str]:
    out = [localize(a, names) for a in argv]
    if out and out[0] == "dexmode":
        # The console script of this very environment, so a venv need not be activated.
        exe = Path(sys.executable).with_name("dexmode")
        out[0] = str(exe) if exe.exists() else (shutil.which("dexmode") or "dexmode")
    return out


def selection(specs: Mapping[str, ServiceSpec], only: Iterable[str] | None) -> list[str]:
    """The services to start, dependencies included, in dependency order."""
    order = dependency_order(specs)
    if not only:
        return order
    wanted: set[str] = set()

    def add(name: str) -> None:
        if name not in specs:
            import difflib

            close = difflib.get_close_matches(name, list(specs), n=1)
            raise LaunchError(f"unknown service {name!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
        if name not in wanted:
            wanted.add(name)
            for dep in specs[name].depends_on:
                add(dep)

    for name in only:
        add(name)
    return [n for n in order if n in wanted]


class Launcher:
    """Starts, health-checks and stops the compose services as local processes.

    Args:
        only: service names to start (their dependencies come too); None = all.
        log_dir: where each service's stdout/stderr goes (``<name>.log``).
        compose_file: the compose file; the repo's by default.
    """

    def __init__(
        self, only: Iterable[str] | None = None, log_dir: Path = Path("out/logs"), compose_file: Path | None = None
    ):
        self._compose_file = compose_file
        self._only = list(only) if only else None
        self.log_dir = log_dir
        self.env: dict[str, str] = dict(os.environ)
        self.running: list[_Running] = []
        self._lock = threading.Lock()

    def _specs(self) -> dict[str, ServiceSpec]:
        return load_compose(self._compose_file, self.env) if self._compose_file else load_compose(env=self.env)

    @property
    def redis_url(self) -> str | None:
        return self.env.get("REDIS_URL")

    def start(self, on_healthy: Any = None) -> None:
        """Start every selected service and wait for its healthcheck; on failure stop what started.

        Services under a compose profile (monitoring: Prometheus, Grafana) are images, not ``dexmode`` commands:
        they are not started, and asking for one says how to run it.
        """
        self.log_dir.mkdir(parents=True, exist_ok=True)
        profiled = profiled_services(self._compose_file or COMPOSE_FILE)
        for name in self._only or ():
            if name in profiled:
                raise LaunchError(f"{name} runs in containers only: docker compose --profile {profiled[name][0]} up")
        names = selection(self._specs(), self._only)
        try:
            for name in names:
                spec = self._specs()[name]  # re-read: REDIS_URL may have been set by the embedded Redis
                self._start_one(spec, names)
                if on_healthy:
                    on_healthy(name)
        except BaseException:
            self.stop()
            raise

    def _start_one(self, spec: ServiceSpec, names: list[str]) -> None:
        if spec.is_redis:
            self._start_redis(spec)
            return
        argv = _resolve_argv(spec.command, dict.fromkeys(names))
        env = dict(self.env)
        env.update({k: localize(v, dict.fromkeys(names)) for k, v in spec.environment.items()})
        log_path = self.log_dir / f"{spec.name}.log"
        with open(log_path, "ab") as fh:
            # Relative paths in the compose file are relative to it, as in the image's WORKDIR.
            cwd = (self._compose_file or COMPOSE_FILE).resolve().parent
            proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True)
        run = _Running(spec, proc, log_path)
        with self._lock:
            self.running.append(run)
        log.info("started %s (pid %d): %s", spec.name, proc.pid, " ".join(argv))
        self._wait_healthy(run, names)

    def _start_redis(self, spec: ServiceSpec) -> None:
        from dexmode.health import redis_ok

        url = self.env.get("REDIS_URL")
        if url:
            if not redis_ok(url):
                raise LaunchError(f"redis: REDIS_URL={url} does not answer PING")
            self.running.append(_Running(spec, None, None))
            log.info("redis: using REDIS_URL=%s", url)
            return
        from services.common.store import acquire_store, store_dir

        store = acquire_store()  # attached when it already runs; started (and stopped with us) otherwise
        self.env["REDIS_URL"] = store.url
        self.running.append(_Running(spec, None, None, embedded=store))
        log.info("redis: embedded store at %s (%s, data in %s)", store.url, store.source, store_dir())

    def _wait_healthy(self, run: _Running, names: list[str]) -> None:
        spec = run.spec
        if not spec.healthcheck:
            return
        argv = _resolve_argv(spec.healthcheck, dict.fromkeys(names))
        deadline = time.monotonic() + spec.start_period_s + spec.interval_s * spec.retries + 5.0
        while time.monotonic() < deadline:
            assert run.proc is not None
            if run.proc.poll() is not None:
                raise LaunchError(f"{spec.name} exited with code {run.proc.returncode}:\n{self.tail(spec.name)}")
            if subprocess.run(argv, capture_output=True, env=self.env, timeout=30).returncode == 0:
                log.info("%s is healthy", spec.name)
                return
            time.sleep(min(spec.interval_s, 1.0))
        raise LaunchError(f"{spec.name} did not become healthy in time:\n{self.tail(spec.name)}")

    def tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.exists():
            return "(no log)"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])

    def dead(self) -> list[str]:
        """Names of started processes that have exited."""
        return [r.spec.name for r in self.running if r.proc is not None and r.proc.poll() is not None]

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM in reverse order, wait up to ``grace_s`` each, then SIGKILL; stop the embedded Redis."""
        with self._lock:
            running, self.running = self.running, []
        for run in reversed(running):
            if run.proc is not None and run.proc.poll() is None:
                run.proc.send_signal(signal.SIGTERM)
                try:
                    run.proc.wait(grace_s)
                except subprocess.TimeoutExpired:
                    log.warning("%s ignored SIGTERM for %.0f s; killing", run.spec.name, grace_s)
                    os.killpg(run.proc.pid, signal.SIGKILL)
                    run.proc.wait()
                log.info("stopped %s (exit %s)", run.spec.name, run.proc.returncode)
            if run.embedded is not None:
                run.embedded.close()
                log.info("closed the embedded store (%s)", run.embedded.source)

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stop_on_signals() -> threading.Event:
    """An event that Ctrl-C/SIGTERM set; install it before starting anything, so no signal finds the default."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def run_forever(launcher: Launcher, stop: threading.Event | None = None) -> int:
    """Block until ``stop`` is set (Ctrl-C/SIGTERM) or a service dies; then stop everything. Returns an exit code."""
    stop = stop or stop_on_signals()
    code = 0
    while not stop.wait(0.5):
        dead = launcher.dead()
        if dead:
            log.error("service(s) exited: %s", ", ".join(dead))
            code = 1
            break
    launcher.stop()
    return code
