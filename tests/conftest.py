"""Shared fixtures. Redis: real servers only (REDIS_URL when set, else a private embedded redis-server)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    """URL of a real Redis: ``REDIS_URL`` when set, else an embedded ``redis-server`` for the session."""
    from services.common.redis_conn import EmbeddedRedis, redis_url_from_env

    url = redis_url_from_env()
    if url:
        yield url
        return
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
