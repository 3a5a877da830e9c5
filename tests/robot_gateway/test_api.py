"""REST adapter over a real core (null backend): lifecycle, 409, e-stop, bad input -> 4xx problem bodies."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from services.common import embodiment as emb
from services.robot_gateway.api import create_app
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore

from .conftest import ScriptedPolicy, wait_until


@pytest.fixture
def client():
    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"),
                       make_infer=lambda spec: ScriptedPolicy())  # fmt: skip
    core.start()
    with TestClient(create_app(core)) as c:
        yield c
    core.shutdown()


def post(c: TestClient, **body):
    return c.post("/v1/episodes", json={"task": "tabletop_pick", "instruction": "pick up the cube", **body})


def test_episode_lifecycle_and_409(client: TestClient) -> None:
    r = post(client, max_steps=100_000, seed=3, instruction="pick up the cube")
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    second = post(client)
    assert second.status_code == 409
    assert second.headers["content-type"].startswith("application/problem+json")
    assert second.json()["status"] == 409 and eid in second.json()["detail"]
    wait_until(lambda: client.get(f"/v1/episodes/{eid}").json()["step"] > 10)
    assert client.get("/v1/robot/state").json()["episode"] == eid
    stopped = client.post(f"/v1/episodes/{eid}/stop").json()
    assert stopped["status"] == "stopped" and stopped["metrics"]["ticks"] == stopped["step"]
    assert [e["id"] for e in client.get("/v1/episodes").json()["episodes"]] == [eid]
    assert post(client, max_steps=5).status_code == 201  # the robot is free again
    assert "dexmode_gateway_ticks_total" in client.get("/metrics").text


def test_estop_refuses_new_episodes_until_reset(client: TestClient) -> None:
    assert client.post("/v1/estop", json={"reason": "test"}).json() == {"estop": True}
    assert client.get("/v1/robot/state").json()["estop"] is True
    r = post(client)
    assert r.status_code == 409 and "e-stop" in r.json()["detail"]
    client.post("/v1/estop/reset")
    assert post(client, max_steps=5).status_code == 201


@pytest.mark.parametrize(
    ("body", "status", "needle"),
    [
        ({"task": "tabletop_pik"}, 422, "did you mean 'tabletop_pick'"),
        ({"task": "tabletop_pick", "mode": "dance"}, 422, "mode"),
        ({"task": "tabletop_pick", "max_steps": 0}, 422, "max_steps"),
        ({"task": "tabletop_pick", "seed": -1}, 422, "seed"),
        ({"task": "tabletop_pick", "bogus": 1}, 422, "bogus"),
        ({"task": "tabletop_pick", "policy": {"copilot_hand": "middle"}}, 422, "copilot_hand"),
        ({"task": "tabletop_pick", "policy": {"axis": "q"}}, 422, "axis"),
        ({"instruction": "no task"}, 422, "task"),
        ({"task": "tabletop_pick", "instruction": ""}, 422, "instruction"),
        ({"task": "tabletop_pick", "cameras": ["head_center"]}, 422, "cameras"),
        ({"task": "tabletop_pick", "image_hz": 0}, 422, "image_hz"),
        ({"task": "tabletop_pick", "image_hz": 51}, 422, "image_hz: must be <= the control rate 50 Hz"),
        ([1, 2, 3], 422, "body"),
    ],
)
def test_bad_input_is_4xx_with_a_clear_body(client: TestClient, body, status: int, needle: str) -> None:
    if isinstance(body, dict) and "instruction" not in body:
        body = {**body, "instruction": "pick up the cube"}
    r = client.post("/v1/episodes", json=body)
    assert r.status_code == status, r.text
    problem = r.json()
    assert problem["status"] == status and needle in problem["detail"]


def test_robot_limits_and_state_name_the_joints_and_the_scene(client: TestClient) -> None:
    limits = client.get("/v1/robot/limits").json()
    assert limits["joints"] == list(emb.JOINT_NAMES)
    assert all(len(limits[k]) == emb.STATE_DIM for k in ("lower", "upper", "max_delta"))
    assert all(lo <= hi for lo, hi in zip(limits["lower"], limits["upper"], strict=True))
    assert limits["max_delta"] == [pytest.approx(0.05)] * emb.STATE_DIM
    assert client.get("/v1/robot/state").json()["scene"] is None  # the null robot serves no scene
    core = GatewayCore(GatewayConfig(backend="mujoco"), make_backend("mujoco", clock="lockstep"))
    core.start()
    try:
        with TestClient(create_app(core)) as c:
            assert c.get("/v1/robot/state").json()["scene"] == "tabletop"
    finally:
        core.shutdown()


def test_a_collection_episode_logs_every_vla_camera_on_every_tick(redis_url: str) -> None:
    from services.common.episode_log.reader import EpisodeReader
    from services.robot_gateway.eplog import RedisSink

    def sink(eid: str, spec: EpisodeSpec) -> RedisSink:
        return RedisSink(redis_url, eid, spec)

    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"), sink)
    core.start()
    try:
        with TestClient(create_app(core)) as c:
            cameras = ["head_left", "wrist_left", "wrist_right"]
            r = c.post("/v1/episodes", json={"task": "idle", "mode": "teleop", "max_steps": 40, "cameras": cameras,
                                             "image_hz": 50})  # fmt: skip
            assert r.status_code == 201, r.text
            eid = r.json()["id"]
            assert r.json()["spec"]["cameras"] == cameras and r.json()["spec"]["image_hz"] == 50
            wait_until(lambda: c.get(f"/v1/episodes/{eid}").json()["status"] == "completed", timeout=30)
    finally:
        core.shutdown()
    with EpisodeReader(redis_url) as reader:
        summary = reader.summary(eid)  # what `dexmode episodes show ID --json` prints
    assert summary.ticks == 40 and dict(summary.cameras) == dict.fromkeys(cameras, 40)


def test_malformed_json_unknown_ids_and_routes(client: TestClient) -> None:
    r = client.post("/v1/episodes", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert client.get("/v1/episodes/nope").status_code == 404
    assert client.post("/v1/episodes/nope/stop").status_code == 404
    assert client.get("/v1/nothing").status_code == 404
    assert client.get("/v1/estop").status_code == 405
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200


def test_with_a_token_every_route_but_the_probes_answers_401_without_it() -> None:
    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"))
    core.start()
    try:
        with TestClient(create_app(core, token="s3cret")) as c:
            app_routes = {(m, r.path) for r in c.app.routes for m in getattr(r, "methods", ()) or ()}
            guarded = sorted((m, p) for m, p in app_routes if p not in ("/healthz", "/readyz") and m != "HEAD")
            assert ("POST", "/v1/episodes") in guarded and ("POST", "/v1/estop/reset") in guarded
            for method, path in guarded:
                r = c.request(method, path.replace("{episode_id}", "nope"))
                assert r.status_code == 401, (method, path, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer" and r.json()["status"] == 401
            assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code in (200, 503)
            wrong = c.get("/v1/episodes", headers={"authorization": "Bearer guess"})
            assert wrong.status_code == 401
            ok = c.post("/v1/estop", json={"reason": "t"}, headers={"authorization": "Bearer s3cret"})
            assert ok.status_code == 200, ok.text
    finally:
        core.shutdown()


def test_the_openapi_document_declares_every_answer() -> None:
    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"))
    for token, extra in ((None, set()), ("t", {"401"})):
        doc = create_app(core, token=token).openapi()
        assert "Problem" in doc["components"]["schemas"]
        for path, ops in doc["paths"].items():
            for method, op in ops.items():
                ok = op["responses"][next(s for s in op["responses"] if s.startswith("2"))]
                if path == "/metrics":
                    assert "text/plain" in ok["content"]
                else:
                    schema = ok["content"]["application/json"]["schema"]
                    assert schema.get("$ref") or schema.get("type"), (method, path, "untyped answer")
                problems = {s for s in op["responses"] if s[0] in "45"}
                for s in problems:
                    assert "application/problem+json" in op["responses"][s]["content"], (method, path, s)
                if path not in ("/healthz", "/readyz", "/metrics"):
                    assert extra <= problems, (method, path)
        create = doc["paths"]["/v1/episodes"]["post"]["responses"]
        assert {"409", "422", "503"} <= set(create)
        assert doc["paths"]["/v1/episodes/{episode_id}"]["get"]["responses"]["404"]
