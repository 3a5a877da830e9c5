"""The embedded episode store: one persistent ``redis-server`` that every command finds again (DESIGN §5, §9).

Which Redis a command uses, first match wins:

1. the URL it was given (``--redis-url``), then ``REDIS_URL``: exactly that server;
2. the store, when it is already running (started by ``dexmode up`` or another command): attached, left running;
3. else the store is started on demand and stopped when the command is done.

The store's data directory is ``$DEXMODE_DATA_DIR/redis``, by default
``${XDG_DATA_HOME:-~/.local/share}/dexmode/redis``.
It holds the append-only file, ``redis.log`` and ``server.json`` (pid and port of the running server).

    with open_store() as url:
        EpisodeReader(url).list_episodes()
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import redis

from services.common.redis_conn import EmbeddedRedis, connect, redis_url_from_env

DATA_ENV = "DEXMODE_DATA_DIR"


def data_home() -> Path:
    """``$DEXMODE_DATA_DIR``, else ``$XDG_DATA_HOME/dexmode``, else ``~/.local/share/dexmode``."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "dexmode"


def store_dir() -> Path:
    """The embedded store's data directory (``data_home()/redis``)."""
    return data_home() / "redis"


@dataclass
class StoreHandle:
    """A Redis the caller may use: ``server`` is set when this handle started it (and so must stop it)."""

    url: str
    server: EmbeddedRedis | None = None
    source: str = "url"
    """``url`` (given or ``REDIS_URL``), ``attached`` (a running store) or ``started`` (started here)."""

    def close(self) -> None:
        """Stop the store when this handle started it; a no-op otherwise."""
        if self.server is not None:
            _forget(self.server)
            self.server.stop()
            self.server = None


def running_store_url(directory: Path | None = None) -> str | None:
    """URL of the store serving ``directory`` (default :func:`store_dir`), or None when none answers."""
    directory = (directory or store_dir()).resolve()
    try:
        state = json.loads((directory / "server.json").read_text())
        url = f"redis://127.0.0.1:{int(state['port'])}/0"
    except (OSError, ValueError, KeyError, TypeError):
        return None
    client = connect(url)
    try:
        # the port may have been taken by another server since: it must be ours, on our directory
        reply = client.config_get("dir")
        served = reply.get("dir") or reply.get(b"dir") or b""  # type: ignore[call-overload]
    except redis.RedisError:
        return None
    finally:
        client.close()
    served = served.decode() if isinstance(served, bytes) else str(served)
    return url if Path(served).resolve() == directory else None


def acquire_store(url: str | None = None, directory: Path | None = None) -> StoreHandle:
    """A Redis by the rules of this module; close the handle when done (or use :func:`open_store`).

    Raises:
        UnavailableError: no ``redis-server`` binary, or it did not start (one line).
    """
    url = url or redis_url_from_env()
    if url:
        return StoreHandle(url)
    directory = directory or store_dir()
    directory.mkdir(parents=True, exist_ok=True)
    with _locked(directory):  # two commands starting at once: the second attaches to the first's server
        running = running_store_url(directory)
        if running:
            return StoreHandle(running, source="attached")
        server = EmbeddedRedis(data_dir=directory).start()
        (directory / "server.json").write_text(json.dumps({"pid": server.pid, "port": server.port}) + "\n")
        return StoreHandle(server.url, server, source="started")


@contextlib.contextmanager
def open_store(url: str | None = None, directory: Path | None = None) -> Iterator[str]:
    """The URL of a Redis for the duration of the block (see :func:`acquire_store`)."""
    handle = acquire_store(url, directory)
    try:
        yield handle.url
    finally:
        handle.close()


def _forget(server: EmbeddedRedis) -> None:
    state = server.data_dir / "server.json"
    with contextlib.suppress(OSError, ValueError):
        if json.loads(state.read_text()).get("pid") == server.pid:
            state.unlink()


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    with open(directory / ".lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
