"""Static checks of docker-compose.yml (no Docker engine here) and of its link to `dexmode up`."""

import shutil
import subprocess

import pytest

from dexmode.compose import COMPOSE_FILE, dependency_order, interpolate, load_compose, localize


def test_compose_parses_and_orders_dependencies():
    specs = load_compose(env={})
    order = dependency_order(specs)
    assert order[0] == "redis" and order[-1] == "robot_gateway"
    assert set(specs["robot_gateway"].depends_on) == {"redis", "vla_server", "copilot_server"}


def test_every_service_has_a_command_and_a_healthcheck():
    for name, spec in load_compose(env={}).items():
        assert spec.command, name
        assert spec.healthcheck, f"{name} has no healthcheck"


def test_gateway_dials_servers_with_dns_round_robin_targets():
    cmd = load_compose(env={})["robot_gateway"].command
    assert cmd[cmd.index("--vla-target") + 1] == "dns:///vla_server:50051"
    assert cmd[cmd.index("--copilot-target") + 1] == "dns:///copilot_server:50061"


def test_vla_server_reserves_a_gpu_and_scales():
    import yaml

    doc = yaml.safe_load(COMPOSE_FILE.read_text())
    vla = doc["services"]["vla_server"]
    assert vla["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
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
def test_docker_compose_config_validates():
    subprocess.run(["docker-compose", "-f", str(COMPOSE_FILE), "config", "-q"], check=True)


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
