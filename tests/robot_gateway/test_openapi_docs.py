"""``/docs`` and ``/redoc`` load everything from the gateway itself: no CDN, so they work on an offline robot."""

from __future__ import annotations

import re
from collections.abc import Iterator
from html.parser import HTMLParser

import pytest
from fastapi.testclient import TestClient

from services.robot_gateway.api import create_app
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import GatewayConfig
from services.robot_gateway.core import GatewayCore


class _Assets(HTMLParser):
    """The ``src`` / ``href`` of a page's scripts, stylesheets and icons."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag in ("script", "link") and (url := a.get("src") or a.get("href")):
            self.urls.append(url)


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"))
    with TestClient(create_app(core)) as c:
        yield c


@pytest.mark.parametrize(("page", "bundle"), [("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")])
def test_the_docs_page_loads_only_what_the_gateway_serves(client: TestClient, page: str, bundle: str) -> None:
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert not re.findall(r"https?://", r.text), "the page points outside the gateway"
    parser = _Assets()
    parser.feed(r.text)
    assert any(u.endswith(bundle) for u in parser.urls), parser.urls
    for url in parser.urls:
        asset = client.get(url)
        assert asset.status_code == 200 and len(asset.content) > 1000, url
    if page == "/docs":
        assert {u.rsplit(".", 1)[-1] for u in parser.urls} >= {"js", "css"}
        assert "url: '/openapi.json'" in r.text and client.get("/openapi.json").json()["paths"]


def test_the_assets_are_not_in_the_openapi_document(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    assert not [p for p in paths if p.startswith(("/docs", "/redoc", "/static"))]
