"""``VlaServerConfig`` from flags, ``DEXMODE_VLA_*``, ``.env`` and defaults; what ``dexmode serve vla`` passes it."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from services.common.errors import ValidationError
from services.vla_server.engine import EngineConfig
from services.vla_server.server import VlaServerConfig


def test_flag_then_env_then_dotenv_then_default(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text(
        "DEXMODE_VLA_PRESET=small\nDEXMODE_VLA_PORT=6000\nDEXMODE_VLA_ENGINE__MAX_QUEUE_DELAY_MS=7\n"
    )
    monkeypatch.setenv("DEXMODE_VLA_PORT", "6001")
    monkeypatch.setenv("DEXMODE_VLA_TOKEN", "s3cret")
    monkeypatch.setenv("DEXMODE_VLA_ENGINE__MAX_BATCH", "16")
    cfg = VlaServerConfig.load(device="cuda", port=None, engine={"resize": "pad"})
    assert (cfg.device, cfg.port, cfg.preset, cfg.token, cfg.dtype) == ("cuda", 6001, "small", "s3cret", "auto")
    assert cfg.engine == EngineConfig(max_batch=16, max_queue_delay_ms=7.0, resize="pad")
    assert VlaServerConfig.load(port=7000).port == 7000
    monkeypatch.setenv("DEXMODE_VLA_TOKEN", "")  # empty = no auth, as before
    assert VlaServerConfig.load().token is None


def test_defaults_and_keywords_match_the_dataclass_it_replaced(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = VlaServerConfig(host="127.0.0.1", port=0, engine=EngineConfig(max_batch=2, warmup=False))
    assert (cfg.preset, cfg.checkpoint, cfg.openpi_port, cfg.grace_s) == ("tiny", None, None, 10.0)
    assert cfg.engine == EngineConfig(max_batch=2, warmup=False) and VlaServerConfig().engine == EngineConfig()
    assert cfg.model_copy(update={"port": 5}).port == 5
    with pytest.raises(ValidationError, match="DEXMODE_VLA_PROT"):
        VlaServerConfig.load(prot=1)


def test_a_bad_env_value_is_one_line_naming_the_variable(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DEXMODE_VLA_PORT", "http")
    with pytest.raises(ValidationError, match=r"^DEXMODE_VLA_PORT: ") as err:
        VlaServerConfig.load()
    assert "\n" not in str(err.value)
    monkeypatch.delenv("DEXMODE_VLA_PORT")
    monkeypatch.setenv("DEXMODE_VLA_ENGINE__RESIZE", "stretch")
    with pytest.raises(ValidationError, match=r"^DEXMODE_VLA_ENGINE__RESIZE: "):
        VlaServerConfig.load()

    from services.vla_server.cli import app

    monkeypatch.setenv("DEXMODE_LOG_FORMAT", "text")
    result = CliRunner().invoke(app, [])
    assert result.exit_code == 1 and "DEXMODE_VLA_ENGINE__RESIZE" in result.output


def test_serve_passes_given_flags_over_the_environment(monkeypatch, tmp_path) -> None:
    import services.vla_server.server as server_mod
    from services.vla_server.cli import app

    seen: list[VlaServerConfig] = []

    class _Captured:
        def __init__(self, config: VlaServerConfig) -> None:
            seen.append(config)

        async def serve_forever(self) -> None:
            return None

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(server_mod, "VlaServer", _Captured)
    monkeypatch.setenv("DEXMODE_LOG_FORMAT", "text")
    monkeypatch.setenv("DEXMODE_VLA_PORT", "6001")
    monkeypatch.setenv("DEXMODE_VLA_OPENPI_PORT", "8000")
    monkeypatch.setenv("DEXMODE_VLA_ENGINE__MAX_BATCH", "16")
    result = CliRunner().invoke(app, ["--port", "6002", "--device", "cuda", "--resize", "pad", "--grace", "3"])
    assert result.exit_code == 0, result.output
    (cfg,) = seen
    assert (cfg.port, cfg.device, cfg.openpi_port, cfg.grace_s, cfg.preset) == (6002, "cuda", 8000, 3.0, "tiny")
    assert cfg.engine == EngineConfig(max_batch=16, resize="pad")
