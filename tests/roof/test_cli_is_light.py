"""`dexmode --help` must not pay for torch or MuJoCo: sub-commands import them inside the command."""

import subprocess
import sys


def test_cli_imports_no_heavy_dependency():
    code = (
        "import sys, dexmode.cli\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'grpc', 'fastapi', 'matplotlib') if m in sys.modules)\n"
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"dexmode.cli imported {out}"


def test_every_mounted_command_answers_help():
    from typer.testing import CliRunner

    from dexmode.cli import _MOUNTS, app

    runner = CliRunner()
    for parent, name, *_ in _MOUNTS:
        path = [name] if parent == "root" else [parent, name]
        res = runner.invoke(app, [*path, "--help"])
        assert res.exit_code == 0 and "Usage" in res.output, f"dexmode {' '.join(path)}: {res.output}"
