"""TLS as one setting (DEXMODE_TLS_DIR): real servers serve it, clients verify it, a client without the CA fails."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.common.clients.copilot import CopilotClient
from services.common.errors import DexmodeError, UnavailableError, ValidationError
from services.common.tls import load_tls, make_pki
from tests.copilot_server.conftest import write_checkpoint
from tests.copilot_server.test_server import LoopbackServer

pytest.importorskip("cryptography")


@pytest.fixture
def pki(tmp_path: Path) -> Path:
    return make_pki(tmp_path / "certs")


@pytest.fixture
def skills(tmp_path: Path) -> Path:
    write_checkpoint(tmp_path / "skills", "hold", ("z+", "z-"), seed=1)
    return tmp_path / "skills"


def test_a_tls_server_talks_to_clients_with_the_ca_and_refuses_the_rest(
    pki: Path, skills: Path, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setenv("DEXMODE_TLS_DIR", str(pki))
    srv = LoopbackServer(skills)  # the common plumbing binds its port with the directory's cert and key
    try:
        with CopilotClient(srv.target) as c:
            assert {s.name for s in c.list_skills()}
        monkeypatch.delenv("DEXMODE_TLS_DIR")  # a plaintext client
        with CopilotClient(srv.target, timeout=1.0) as c, pytest.raises(DexmodeError):
            c.list_skills()
        other = make_pki(tmp_path / "other")  # a client trusting another authority
        monkeypatch.setenv("DEXMODE_TLS_DIR", str(other))
        with CopilotClient(srv.target, timeout=1.0) as c, pytest.raises(UnavailableError):
            c.list_skills()
        monkeypatch.setenv("DEXMODE_TLS_DIR", str(pki))
        probe = [sys.executable, "-m", "dexmode.cli", "health", "grpc", srv.target]
        assert subprocess.run(probe, capture_output=True, timeout=60).returncode == 0  # the compose healthcheck
    finally:
        monkeypatch.setenv("DEXMODE_TLS_DIR", str(pki))
        srv.stop()


def test_off_unless_set_and_a_half_made_directory_is_one_line(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("DEXMODE_TLS_DIR", raising=False)
    assert load_tls() is None
    (tmp_path / "ca.pem").write_text("x")
    with pytest.raises(ValidationError, match=r"lacks cert.pem, key.pem") as err:
        load_tls(tmp_path)
    assert "\n" not in str(err.value)
