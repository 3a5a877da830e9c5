"""``dexmode sim`` commands through typer's runner."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from services.common import embodiment as emb
from sim.cli import app


def test_info_json() -> None:
    res = CliRunner().invoke(app, ["info", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["actuated_dof"] == 63
    assert out["joints"] == {g: list(emb.JOINT_NAMES[s]) for g, s in emb.GROUPS.items()}
    assert out["sensors"] == {"force": 14, "tactile": 60}
    assert set(emb.CAMERAS) <= set(out["cameras"])
    assert out["timestep"] == 0.002 and out["control_hz"] == emb.CONTROL_HZ


def test_render_writes_a_png(tmp_path: Path) -> None:
    f = tmp_path / "x.png"
    args = ["render", "--scene", "inhand/tennis", "--camera", "inhand", "--out", str(f), "--height", "60"]
    res = CliRunner().invoke(app, [*args, "--width", "80"])
    assert res.exit_code == 0, res.output
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_module_level_imports_are_light() -> None:
    import ast

    tree = ast.parse((Path(__file__).parents[2] / "sim" / "cli.py").read_text())
    mods = {a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in tree.body if isinstance(n, ast.ImportFrom) and n.module}
    assert mods <= {"__future__", "json", "os", "typing", "typer"}


def test_expert_peels_through_a_copilot_server_it_starts() -> None:
    """``dexmode sim expert --task apple_peeling``: the rotations go through IMCopilot on a loopback server."""
    res = CliRunner().invoke(app, ["expert", "--task", "apple_peeling", "--seeds", "1", "--seed", "8", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output[res.output.index('{"task"') :])  # after the progress bar's last redraw
    assert out["copilot"] is True and out["pcr_mean"] >= 0.75 and "pcr_25_mean" in out
