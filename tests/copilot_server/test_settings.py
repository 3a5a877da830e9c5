"""``ServeOptions`` from flags, ``DEXMODE_COPILOT_*``, ``.env`` and defaults; what ``dexmode serve copilot`` passes."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from services.common.errors import ValidationError
from services.copilot_server.server import ServeOptions


@pytest.fixture(autouse=True)
def _keep_test_logging(monkeypatch) -> None:
    """``serve`` routes the root logger to stderr as JSON; CliRunner's stderr closes after the call."""
    import services.common.grpc_server as grpc_server

    monkeypatch.setattr(grpc_server, "configure_json_logging", lambda *a, **k: None)


def test_flag_then_env_then_dotenv_then_default(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text("DEXMODE_COPILOT_PORT=6000\nDEXMODE_COPILOT_GRACE_S=2\nDEXMODE_COPILOT_HOST=::\n")
    monkeypatch.setenv("DEXMODE_COPILOT_PORT", "6001")
    monkeypatch.setenv("DEXMODE_COPILOT_TOKEN", "s3cret")
    monkeypatch.setenv("DEXMODE_COPILOT_SKILLS", "rotate, hold")
    opts = ServeOptions.load(host="127.0.0.1", port=None, checkpoints=str(tmp_path))
    assert (opts.host, opts.port, opts.grace_s, opts.token) == ("127.0.0.1", 6001, 2.0, "s3cret")
    assert opts.skills == ("rotate", "hold") and opts.checkpoints == tmp_path and opts.metrics_port is None
    assert ServeOptions.load(skills="hold").skills == ("hold",) and ServeOptions.load(skills="").skills is None
    monkeypatch.setenv("DEXMODE_COPILOT_TOKEN", "")  # empty = no auth, as before
    assert ServeOptions.load().token is None


def test_defaults_and_keywords_match_the_dataclass_it_replaced(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    opts = ServeOptions(host="127.0.0.1", port=0, checkpoints=Path("x"), token="t", grace_s=1.0)
    assert (opts.metrics_port, opts.skills, opts.checkpoints) == (None, None, Path("x"))
    assert ServeOptions() == ServeOptions(host="0.0.0.0", port=50061, grace_s=5.0)
    assert opts.model_copy(update={"port": 5}).port == 5


def test_a_bad_env_value_is_one_line_naming_the_variable(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DEXMODE_COPILOT_METRICS_PORT", "on")
    with pytest.raises(ValidationError, match=r"^DEXMODE_COPILOT_METRICS_PORT: ") as err:
        ServeOptions.load()
    assert "\n" not in str(err.value)

    from services.copilot_server.cli import serve_app

    result = CliRunner().invoke(serve_app, [])
    assert result.exit_code == 1 and "DEXMODE_COPILOT_METRICS_PORT" in result.output


def test_serve_passes_given_flags_over_the_environment(monkeypatch, tmp_path) -> None:
    import services.copilot_server.server as server_mod
    from services.copilot_server.cli import serve_app

    seen: list[ServeOptions] = []

    async def captured(options: ServeOptions) -> None:
        seen.append(options)

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(server_mod, "serve", captured)
    monkeypatch.setenv("DEXMODE_COPILOT_PORT", "6001")
    monkeypatch.setenv("DEXMODE_COPILOT_GRACE_S", "2")
    monkeypatch.setenv("DEXMODE_COPILOT_SKILLS", "rotate")
    result = CliRunner().invoke(serve_app, ["--port", "6002", "--skills", "hold,rotate", "--metrics-port", "9102"])
    assert result.exit_code == 0, result.output
    (opts,) = seen
    assert (opts.port, opts.grace_s, opts.metrics_port, opts.skills) == (6002, 2.0, 9102, ("hold", "rotate"))
