"""The REST API against its own OpenAPI document (schemathesis): a real core on the null backend, in-process.

Every operation gets generated requests, valid and invalid; each answer must be no 5xx, a declared status code with
its declared content type, and a body its schema accepts (``call_and_validate`` runs schemathesis' checks).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from services.robot_gateway.api import create_app
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import GatewayConfig
from services.robot_gateway.core import GatewayCore

from .conftest import ScriptedPolicy

EXAMPLES = 100
"""Generated requests per operation (valid and invalid): the 11 operations take seconds, not minutes."""


CORE = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"),
                   make_infer=lambda spec: ScriptedPolicy())  # fmt: skip
schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(CORE))
"""Loaded at collection, one test per operation (``schemathesis.pytest.from_fixture`` fails under pytest 9.2); the
robot connects only while this module's tests run."""


@pytest.fixture(scope="module", autouse=True)
def _connected() -> Iterator[None]:
    CORE.start()
    yield
    CORE.shutdown()


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
def test_every_answer_conforms_to_the_document(case) -> None:
    case.call_and_validate()
    loop = CORE.active()  # the next request meets an idle robot again: episodes answer 201, not 409
    if loop is not None:
        CORE.stop_episode(loop.id)
    CORE.reset_estop()


def test_what_the_contract_found_stays_fixed() -> None:
    """Each was a schemathesis finding: checked by hand too, so that a regression names itself."""
    from fastapi.testclient import TestClient

    with TestClient(create_app(CORE)) as c:
        allow = c.request("OPTIONS", "/v1/episodes").headers["allow"]
        assert {"GET", "POST"} <= set(allow.split(", "))  # both routes of the path, not the first one's
        r = c.post("/v1/estop", content=b"\x80 not UTF-8", headers={"content-type": "application/json"})
        assert r.status_code == 400 and r.headers["content-type"].startswith("application/problem+json")
        body = {"task": "idle", "mode": "teleop"}
        assert c.post("/v1/episodes", json={**body, "max_steps": True}).status_code == 422  # no bool as an integer
        assert c.post("/v1/episodes", json={**body, "image_hz": 5e-324}).status_code == 422  # was a 500
        ok = c.post("/v1/episodes", json={**body, "max_steps": 7.0})  # JSON Schema's integer
        assert ok.status_code == 201 and ok.json()["spec"]["max_steps"] == 7, ok.text
        CORE.stop_episode(ok.json()["id"])
        props = c.get("/openapi.json").json()["components"]["schemas"]["EpisodeCreate"]["properties"]
        assert "tabletop_pick" in props["task"]["enum"] and props["seed"]["maximum"] == 2**53 - 1
