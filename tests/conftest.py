"""Shared fixtures. Redis: real servers only, each started by the tests (never a server they did not start).

At import, before any test or subprocess: ``REDIS_URL`` is dropped, and the embedded store, the spill
directory and the run outputs of the commands under test point into one temporary directory, so no test
touches the user's store, home or a shared Redis.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator

import pytest

_SANDBOX = tempfile.mkdtemp(prefix="dexmode-tests-")
atexit.register(shutil.rmtree, _SANDBOX, ignore_errors=True)
for _var in ("REDIS_URL", "DEXMODE_VLA_TOKEN", "DEXMODE_COPILOT_TOKEN"):  # tests set these where they mean to
    os.environ.pop(_var, None)
os.environ["DEXMODE_DATA_DIR"] = os.path.join(_SANDBOX, "data")
os.environ["DEXMODE_SPILL_DIR"] = os.path.join(_SANDBOX, "spill")


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    """URL of an embedded ``redis-server`` this test session started (on a free port, temporary data)."""
    from services.common.redis_conn import EmbeddedRedis

    with EmbeddedRedis() as server:
        yield server.url


@pytest.fixture
def episode_id(redis_url: str) -> Iterator[str]:
    """A unique episode id; every key of that episode is deleted after the test."""
    from services.common.episode_log.schema import INDEX_KEY, episode_keys
    from services.common.redis_conn import connect

    eid = f"test-{uuid.uuid4().hex[:12]}"
    yield eid
    client = connect(redis_url)
    try:
        client.delete(*episode_keys(eid))
        client.zrem(INDEX_KEY, eid)
    finally:
        client.close()
