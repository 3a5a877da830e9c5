"""Import layering, read from the source (AST): a floor never imports the floors that sit on it.

``services/common`` is the ground floor every service stands on; ``services/teleop_gateway`` (the operator
station) talks to the robot gateway only over the wire, through the contract in ``services/common``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ROBOT_GATEWAY = "services.robot_gateway"


def imported_modules(path: Path, root: Path = ROOT) -> Iterator[tuple[int, str]]:
    """(line, module) for every import in ``path``, relative imports resolved against its package under ``root``."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            yield node.lineno, base
            yield from ((node.lineno, f"{base}.{alias.name}") for alias in node.names)


def offending_imports(folder: str, forbidden: str, root: Path = ROOT) -> list[str]:
    """``file:line module`` for each import of ``forbidden`` (or a submodule) under ``root / folder``."""
    hits = []
    for path in sorted((root / folder).rglob("*.py")):
        for line, module in imported_modules(path, root):
            if module == forbidden or module.startswith(forbidden + "."):
                hits.append(f"{path.relative_to(root)}:{line} {module}")
    return sorted(set(hits))


def test_the_scanner_finds_absolute_relative_and_nested_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "services" / "teleop_gateway" / "station"
    pkg.mkdir(parents=True)
    (pkg / "ok.py").write_text("import numpy as np\nfrom services.common.teleop import Feedback\n")
    (pkg / "bad.py").write_text(
        "import services.robot_gateway.core\n"
        "from ...robot_gateway import teleop\n"
        "def f():\n    from services import robot_gateway\n"
    )
    assert offending_imports("services/teleop_gateway", ROBOT_GATEWAY, tmp_path) == [
        "services/teleop_gateway/station/bad.py:1 services.robot_gateway.core",
        "services/teleop_gateway/station/bad.py:2 services.robot_gateway",
        "services/teleop_gateway/station/bad.py:2 services.robot_gateway.teleop",
        "services/teleop_gateway/station/bad.py:4 services.robot_gateway",
    ]


def test_teleop_gateway_imports_nothing_from_robot_gateway() -> None:
    assert (ROOT / "services" / "teleop_gateway").is_dir()
    assert offending_imports("services/teleop_gateway", ROBOT_GATEWAY) == []
    # the teleop contract it will use lives in services/common, which must stand on its own as well
    assert offending_imports("services/common", ROBOT_GATEWAY) == []
    assert offending_imports("services/common", "services.teleop_gateway") == []
