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


def test_every_mounted_command_is_available():
    from typer.main import get_command

    from dexmode.cli import app

    def walk(cmd, path=()):
        for name, sub in getattr(cmd, "commands", {}).items():
            yield path + (name,), sub
            yield from walk(sub, path + (name,))

    unavailable = [" ".join(p) for p, c in walk(get_command(app)) if "[unavailable]" in (c.help or "")]
    assert unavailable == []
