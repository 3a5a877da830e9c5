"""Static checks of docker-compose.yml (no Docker engine here) and of its link to `dexmode up`."""

import os
import shutil
import subprocess

import pytest

from dexmode.compose import COMPOSE_FILE, dependency_order, interpolate, load_compose, localize

GPU_FILE = COMPOSE_FILE.with_name("docker-compose.gpu.yml")


def test_compose_parses_and_orders_dependencies():
    specs = load_compose(env={})
    order = dependency_order(specs)
    assert order[0] == "redis" and order[-2:] == ["robot_gateway", "teleop_gateway"]
    assert set(specs["robot_gateway"].depends_on) == {"redis", "vla_server", "copilot_server"}
    assert set(specs["teleop_gateway"].depends_on) == {"robot_gateway"}


def test_teleop_gateway_stands_on_common_alone():
    """Its image carries no sim and no deep-learning framework; it dials the robot gateway by service name."""
    text = (COMPOSE_FILE.parent / "docker/teleop_gateway.Dockerfile").read_text()
    assert "COPY sim" not in text and "torch" not in text and "requirements/teleop.lock" in text
    cmd = load_compose(env={})["teleop_gateway"].command
    assert cmd[cmd.index("--robot-url") + 1] == "http://robot_gateway:8080"
    assert cmd[cmd.index("--robot-grpc") + 1] == "robot_gateway:50071"


def test_every_service_has_a_command_and_a_healthcheck():
    for name, spec in load_compose(env={}).items():
        assert spec.command, name
        assert spec.healthcheck, f"{name} has no healthcheck"


def test_gateway_dials_servers_with_dns_round_robin_targets():
    cmd = load_compose(env={})["robot_gateway"].command
    assert cmd[cmd.index("--vla-target") + 1] == "dns:///vla_server:50051"
    assert cmd[cmd.index("--copilot-target") + 1] == "dns:///copilot_server:50061"


def test_the_default_runs_anywhere_and_the_gpu_override_reserves_one_gpu_per_vla_server():
    import yaml

    vla = yaml.safe_load(COMPOSE_FILE.read_text())["services"]["vla_server"]
    assert "deploy" not in vla and vla["environment"]["DEXMODE_VLA_DEVICE"] == "${VLA_DEVICE:-cpu}"
    gpu = yaml.safe_load(GPU_FILE.read_text())["services"]["vla_server"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    assert gpu["environment"]["DEXMODE_VLA_DEVICE"] == "cuda"
    # --scale needs no fixed host port and no container_name.
    assert "ports" not in vla and "container_name" not in vla


def test_every_service_command_is_a_dexmode_command_that_exists():
    from typer.main import get_command

    from dexmode.cli import app

    root = get_command(app)
    for name, spec in load_compose(env={}).items():
        if spec.is_redis:
            continue
        assert spec.command[0] == "dexmode", name
        group = root
        for word in spec.command[1:]:
            if word.startswith("-"):
                break
            commands = group.commands  # type: ignore[attr-defined]
            assert word in commands, f"{name}: `dexmode {' '.join(spec.command[1:])}` has no command {word!r}"
            group = commands[word]
        assert group.callback is not None, f"{name}: `{' '.join(spec.command)}` is a group, not a command"


def test_interpolation_and_localisation():
    assert interpolate("${A:-x}-${B}", {"B": "b"}) == "x-b"
    names = {"redis", "vla_server"}
    assert localize("redis://redis:6379/0", names) == "redis://127.0.0.1:6379/0"
    assert localize("dns:///vla_server:50051", names) == "dns:///127.0.0.1:50051"
    assert localize("vla_server:50051", names) == "127.0.0.1:50051"
    assert localize("redis-cli", names) == "redis-cli"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose (Debian package) not installed")
@pytest.mark.parametrize("files", [[COMPOSE_FILE], [COMPOSE_FILE, GPU_FILE]], ids=["default", "gpu"])
def test_docker_compose_config_validates(files):
    args = [a for f in files for a in ("-f", str(f))]
    env = {**os.environ, "REDIS_PASSWORD": "test-only"}
    subprocess.run(["docker-compose", *args, "config", "-q"], check=True, env=env)
    unset = {k: v for k, v in env.items() if k != "REDIS_PASSWORD"}
    res = subprocess.run(["docker-compose", *args, "config", "-q"], env=unset, capture_output=True, text=True)
    assert res.returncode != 0 and "REDIS_PASSWORD" in res.stderr  # containers refuse to start without one


def test_every_built_service_has_its_dockerfile():
    import yaml

    doc = yaml.safe_load(COMPOSE_FILE.read_text())
    for name, svc in doc["services"].items():
        if "build" in svc:
            dockerfile = COMPOSE_FILE.parent / svc["build"]["dockerfile"]
            text = dockerfile.read_text()
            assert "HEALTHCHECK" in text and "dexmode" in text, name
    assert "cuda" in (COMPOSE_FILE.parent / "docker/vla_server.Dockerfile").read_text().lower()
    assert "torch" not in (COMPOSE_FILE.parent / "docker/robot_gateway.Dockerfile").read_text()


def test_env_file_list_environment_and_dotenv_interpolation(tmp_path):
    (tmp_path / ".env").write_text("PRESET=from_dotenv\nPORT=7000\n")
    (tmp_path / "svc.env").write_text("A=from_file\nB=from_file\n")
    (tmp_path / "docker-compose.yml").write_text(
        "services:\n"
        "  web:\n"
        "    command: [serve, '--preset', '${PRESET:-tiny}', '--port', '${PORT}']\n"
        "    env_file: [svc.env, {path: missing.env, required: false}]\n"
        "    environment: ['B=from_list', 'C=${PRESET}', 'FROM_SHELL', 'UNSET_IN_SHELL']\n"
    )
    spec = load_compose(tmp_path / "docker-compose.yml", env={"PORT": "8000", "FROM_SHELL": "shell"})["web"]
    assert spec.command == ("serve", "--preset", "from_dotenv", "--port", "8000")  # the shell wins over .env
    assert dict(spec.environment) == {"A": "from_file", "B": "from_list", "C": "from_dotenv", "FROM_SHELL": "shell"}
    (tmp_path / "docker-compose.yml").write_text("services:\n  web:\n    command: [x]\n    env_file: nope.env\n")
    with pytest.raises(ValueError, match="nope.env not found"):
        load_compose(tmp_path / "docker-compose.yml", env={})


def test_nested_defaults_and_required_variables():
    assert interpolate("redis://:${PW:-}@redis:6379/0", {}) == "redis://:@redis:6379/0"
    assert interpolate("${URL:-redis://:${PW:-x}@h}", {"PW": "s"}) == "redis://:s@h"
    assert interpolate("${URL:-redis://:${PW:-x}@h}", {"URL": "redis://e:1/0"}) == "redis://e:1/0"
    assert interpolate("${A}", {"A": "${B}"}, strict=True) == "${B}"  # a value is not interpolated again
    with pytest.raises(ValueError, match="PW: set it"):
        interpolate("--requirepass ${PW:?set it}", {})
    assert interpolate("--requirepass ${PW:?set it}", {}, strict=False) == "--requirepass "


def test_containers_get_a_redis_password_and_every_token_reaches_its_service():
    import yaml

    doc = yaml.safe_load(COMPOSE_FILE.read_text())
    redis = doc["services"]["redis"]
    assert "ports" not in redis and any(v.startswith("redis-data:") for v in redis["volumes"])
    assert "--requirepass" in redis["command"]
    specs = load_compose(env={"REDIS_PASSWORD": "pw", "DEXMODE_VLA_TOKEN": "v", "DEXMODE_COPILOT_TOKEN": "c"})
    assert specs["robot_gateway"].environment["REDIS_URL"] == "redis://:pw@redis:6379/0"
    assert specs["vla_server"].environment["DEXMODE_VLA_TOKEN"] == "v"
    assert specs["copilot_server"].environment["DEXMODE_COPILOT_TOKEN"] == "c"
    gw = specs["robot_gateway"].environment
    assert (gw["DEXMODE_VLA_TOKEN"], gw["DEXMODE_COPILOT_TOKEN"]) == ("v", "c")  # the gateway is their client
    assert all(p.startswith("127.0.0.1:") for p in yaml.safe_load(COMPOSE_FILE.read_text())["services"][
        "robot_gateway"]["ports"] for p in [interpolate(p, {})])  # fmt: skip
    assert load_compose(env={})["redis"].command  # locally the store is embedded: no password needed
