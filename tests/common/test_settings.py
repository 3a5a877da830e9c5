"""The shared settings base: precedence, "None = not given", one-line errors that name the variable."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import pydantic
import pytest
from pydantic_settings import SettingsConfigDict

from services.common.errors import ValidationError
from services.common.settings import EmptyIsNone, Settings


@dataclass(frozen=True)
class _Inner:
    size: int = 1


class _Demo(Settings):
    model_config = SettingsConfigDict(env_prefix="DEXMODE_DEMO_", env_nested_delimiter="__")
    name: str = "default"
    rate: float = 1.0
    token: Annotated[str | None, EmptyIsNone] = None
    inner: _Inner = pydantic.Field(default_factory=_Inner)


def test_flag_then_env_then_dotenv_then_default(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text("DEXMODE_DEMO_NAME=from-dotenv\nDEXMODE_DEMO_RATE=3\nDEXMODE_DEMO_INNER__SIZE=4\n")
    monkeypatch.setenv("DEXMODE_DEMO_RATE", "2")
    assert _Demo.load(name="flag", rate=None).name == "flag"  # None = not given
    cfg = _Demo.load(name=None)
    assert (cfg.name, cfg.rate, cfg.inner, cfg.token) == ("from-dotenv", 2.0, _Inner(4), None)
    (tmp_path / ".env").unlink()
    monkeypatch.delenv("DEXMODE_DEMO_RATE")
    assert _Demo.load() == _Demo(name="default", rate=1.0)


def test_bad_values_are_one_line_errors_naming_the_variable(monkeypatch) -> None:
    monkeypatch.setenv("DEXMODE_DEMO_RATE", "fast")
    with pytest.raises(ValidationError, match=r"^DEXMODE_DEMO_RATE: .*valid number") as err:
        _Demo.load()
    assert "\n" not in str(err.value)
    monkeypatch.delenv("DEXMODE_DEMO_RATE")
    monkeypatch.setenv("DEXMODE_DEMO_INNER__SIZE", "big")
    with pytest.raises(ValidationError, match=r"^DEXMODE_DEMO_INNER__SIZE: "):
        _Demo.load()
    monkeypatch.delenv("DEXMODE_DEMO_INNER__SIZE")
    with pytest.raises(ValidationError, match=r"^DEXMODE_DEMO_NAMES: not a setting"):
        _Demo.load(names="typo")  # unknown flags are errors, as a dataclass's keywords are


def test_a_shared_dotenv_with_other_services_keys_is_fine(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)  # compose's interpolation keys and the other services' prefixes live here too
    (tmp_path / ".env").write_text("VLA_PRESET=small\nDEXMODE_ROBOT_BACKEND=null\nDEXMODE_DEMO_NAME=mine\n")
    assert _Demo.load().name == "mine"


def test_frozen_and_empty_token_is_none(monkeypatch) -> None:
    monkeypatch.setenv("DEXMODE_DEMO_TOKEN", "")
    cfg = _Demo.load()
    assert cfg.token is None and _Demo.load(token="s3cret").token == "s3cret"
    with pytest.raises(pydantic.ValidationError):
        cfg.name = "other"  # type: ignore[misc]
    assert cfg.model_copy(update={"name": "copy"}).name == "copy" and cfg.name == "default"


def test_settings_module_stays_light() -> None:
    import subprocess
    import sys

    code = "import sys, services.common.settings; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
