"""The Kubernetes manifests: rendered with `kubectl kustomize`, validated offline against the Kubernetes schemas."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
OVERLAYS = ("cpu", "gpu")
pytestmark = pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl (Debian package) not installed")


def render(overlay: str) -> list[dict]:
    out = subprocess.run(
        ["kubectl", "kustomize", str(ROOT / "deploy" / "k8s" / "overlays" / overlay)],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    return [d for d in yaml.safe_load_all(out.stdout) if d]


def by(docs: list[dict], kind: str, name: str) -> dict:
    return next(d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name)


def containers(docs: list[dict]) -> list[tuple[str, dict]]:
    return [
        (d["metadata"]["name"], c)
        for d in docs
        if d["kind"] in ("Deployment", "StatefulSet")
        for c in d["spec"]["template"]["spec"]["containers"]
    ]


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_the_overlay_renders_and_validates_against_the_schemas(overlay: str) -> None:
    kubernetes_validate = pytest.importorskip("kubernetes_validate")
    docs = render(overlay)
    for doc in docs:
        kubernetes_validate.validate(doc, "1.32.0", strict=True)
    assert {d["kind"] for d in docs} >= {"Namespace", "StatefulSet", "Deployment", "Service", "HorizontalPodAutoscaler"}


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_every_container_has_resources_probes_and_no_root(overlay: str) -> None:
    docs = render(overlay)
    for name, c in containers(docs):
        assert {"requests", "limits"} <= set(c["resources"]), name
        assert "readinessProbe" in c and "livenessProbe" in c, name
    for d in docs:
        if d["kind"] in ("Deployment", "StatefulSet"):
            assert d["spec"]["template"]["spec"]["securityContext"]["runAsNonRoot"] is True, d["metadata"]["name"]


def test_vla_servers_scale_behind_a_headless_service_and_take_one_gpu_each_in_the_gpu_overlay() -> None:
    cpu, gpu = render("cpu"), render("gpu")
    assert by(cpu, "Service", "vla-server")["spec"]["clusterIP"] == "None"
    assert by(cpu, "HorizontalPodAutoscaler", "vla-server")["spec"]["metrics"][0]["pods"]["metric"]["name"] == (
        "dexmode_vla_queue_depth"
    )
    vla = dict(containers(gpu))["vla-server"]
    assert vla["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert {"name": "DEXMODE_VLA_DEVICE", "value": "cuda"} in vla["env"]
    assert "nvidia.com/gpu" not in dict(containers(cpu))["vla-server"]["resources"]["limits"]


def test_redis_keeps_its_data_and_needs_the_password_every_client_gets() -> None:
    docs = render("cpu")
    redis = by(docs, "StatefulSet", "redis")
    assert redis["spec"]["volumeClaimTemplates"][0]["metadata"]["name"] == "data"
    assert "$(REDIS_PASSWORD)" in redis["spec"]["template"]["spec"]["containers"][0]["args"]
    gw = dict(containers(docs))["robot-gateway-robot0"]
    env = {e["name"]: e for e in gw["env"]}
    assert env["REDIS_URL"]["value"] == "redis://:$(REDIS_PASSWORD)@redis:6379/0"
    assert {"DEXMODE_ROBOT_TOKEN", "DEXMODE_VLA_TOKEN", "DEXMODE_COPILOT_TOKEN"} <= set(env)


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_the_teleop_gateway_is_one_station_per_robot_dialing_its_gateway_by_the_service_name(overlay: str) -> None:
    docs = render(overlay)
    dep = by(docs, "Deployment", "teleop-gateway-robot0")
    assert dep["spec"]["replicas"] == 1 and dep["spec"]["strategy"]["type"] == "Recreate"
    pod = dep["spec"]["template"]["spec"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    (tg,) = pod["containers"]
    assert tg["image"] == "dexmode/teleop_gateway:latest"
    robot = by(docs, "Service", "robot-gateway-robot0")
    robot_ports = {p["name"]: p["port"] for p in robot["spec"]["ports"]}
    args = tg["command"]
    assert args[args.index("--robot-url") + 1] == f"http://robot-gateway-robot0:{robot_ports['http']}"
    assert args[args.index("--robot-grpc") + 1] == f"robot-gateway-robot0:{robot_ports['teleop']}"
    assert tg["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert tg["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    env = {e["name"]: e for e in tg["env"]}
    for name, key in (("DEXMODE_TELEOP_TOKEN", "teleop-token"), ("DEXMODE_ROBOT_TOKEN", "robot-token")):
        assert env[name]["valueFrom"]["secretKeyRef"] == {"name": "dexmode", "key": key, "optional": True}
    mount = next(m for m in tg["volumeMounts"] if m["mountPath"] == env["DEXMODE_TELEOP_CALIBRATION_DIR"]["value"])
    assert mount["readOnly"] is True
    volume = next(v for v in pod["volumes"] if v["name"] == mount["name"])
    assert volume["configMap"] == {"name": "teleop-calibration", "optional": True}
    svc = by(docs, "Service", "teleop-gateway-robot0")
    assert svc["spec"]["selector"] == dep["spec"]["selector"]["matchLabels"]
    assert {p["name"]: p["port"] for p in svc["spec"]["ports"]} == {"http": 8090, "grpc": 50081}
