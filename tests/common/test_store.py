"""The embedded store: persistent across commands, attached when running, stopped by whoever started it."""

from __future__ import annotations

import json
import threading
from pathlib import Path

from services.common.redis_conn import EmbeddedRedis, connect
from services.common.store import acquire_store, data_home, open_store, running_store_url, store_dir


def test_where_it_lives(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DEXMODE_DATA_DIR", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert store_dir() == tmp_path / "xdg" / "dexmode" / "redis"
    monkeypatch.setenv("DEXMODE_DATA_DIR", str(tmp_path / "mine"))
    assert data_home() == tmp_path / "mine" and store_dir() == tmp_path / "mine" / "redis"


def test_data_survives_stop_and_start(tmp_path: Path) -> None:
    with open_store(directory=tmp_path) as url:
        connect(url).set("kept", b"yes")
    assert running_store_url(tmp_path) is None and not (tmp_path / "server.json").exists()
    with open_store(directory=tmp_path) as url:
        assert connect(url).get("kept") == b"yes"


def test_a_second_user_attaches_and_only_the_starter_stops_it(tmp_path: Path) -> None:
    first = acquire_store(directory=tmp_path)
    second = acquire_store(directory=tmp_path)
    assert (first.source, second.source) == ("started", "attached") and first.url == second.url
    second.close()
    assert connect(first.url).ping()
    first.close()
    assert running_store_url(tmp_path) is None


def test_concurrent_starts_share_one_server(tmp_path: Path) -> None:
    handles: list = []
    threads = [threading.Thread(target=lambda: handles.append(acquire_store(directory=tmp_path))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert len({h.url for h in handles}) == 1 and [h.source for h in handles].count("started") == 1
    finally:
        for h in sorted(handles, key=lambda h: h.source):  # attached ones first
            h.close()


def test_a_stale_record_or_a_stranger_on_the_port_is_not_attached(tmp_path: Path) -> None:
    with EmbeddedRedis() as stranger:  # another Redis, on another directory, on the recorded port
        (tmp_path / "server.json").write_text(json.dumps({"pid": 1, "port": stranger.port}))
        assert running_store_url(tmp_path) is None
        with open_store(directory=tmp_path) as url:
            assert url != stranger.url and running_store_url(tmp_path) == url
    (tmp_path / "server.json").write_text("not json")
    assert running_store_url(tmp_path) is None


def test_a_given_url_is_used_as_is(tmp_path: Path, redis_url: str) -> None:
    handle = acquire_store(redis_url, directory=tmp_path / "never")
    assert (handle.url, handle.source, handle.server) == (redis_url, "url", None)
    handle.close()
    assert not (tmp_path / "never").exists()
