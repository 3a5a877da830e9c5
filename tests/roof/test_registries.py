"""Skill and task names are spelled in their registries only; the code reads the registries.

An AST scan of the product code (``services/``, ``sim/``, ``dexmode/``): a task name may appear as a string only in
``services/common/tasks.py`` (and the task files of ``sim/tasks/``); a skill name only in
``services/common/skills.py``, wherever it is used *as a skill*: compared with, assigned to, defaulted or passed as
something named ``skill``, inside a ``Literal[...]``, or as the head of a preset name (``f"rotate_{axis}"``).
``"hold"`` is also a hand source (``embodiment.HAND_SOURCES``); as such it is not a skill and is not flagged.
"""

from __future__ import annotations

import ast
from pathlib import Path

from services.common.skills import SKILL_NAMES
from services.common.tasks import TASK_NAMES

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ("services", "sim", "dexmode")
SKILL_HOMES = {"services/common/skills.py"}
TASK_HOMES = {"services/common/tasks.py"}


def _sources() -> list[tuple[str, ast.AST]]:
    out = []
    for top in PRODUCT:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if "/proto_gen/" in rel:
                continue
            out.append((rel, ast.parse(path.read_text(), filename=rel)))
    return out


def _names_skill(node: ast.AST | None) -> bool:
    """Whether an expression or target names a skill (``skill``, ``self.spec.skill``, ``default_skill``...)."""
    if isinstance(node, ast.Name):
        return "skill" in node.id.lower()
    if isinstance(node, ast.Attribute):
        return "skill" in node.attr.lower()
    if isinstance(node, ast.arg):
        return "skill" in node.arg.lower()
    return False


def _skill_constants(tree: ast.AST) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []

    def consts(node: ast.AST) -> list[ast.Constant]:
        return [n for n in ast.walk(node) if isinstance(n, ast.Constant) and n.value in SKILL_NAMES]

    for node in ast.walk(tree):
        hits: list[ast.Constant] = []
        if isinstance(node, ast.Compare) and any(_names_skill(x) for x in [node.left, *node.comparators]):
            hits = [c for x in [node.left, *node.comparators] for c in consts(x)]
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(_names_skill(t) for t in targets) and node.value is not None:
                hits = consts(node.value)
        elif isinstance(node, ast.keyword) and node.arg and "skill" in node.arg.lower():
            hits = consts(node.value)
        elif isinstance(node, ast.arguments):
            args = [*node.posonlyargs, *node.args]
            pairs = list(zip(args[len(args) - len(node.defaults) :], node.defaults, strict=True))
            pairs += [(a, d) for a, d in zip(node.kwonlyargs, node.kw_defaults, strict=True) if d is not None]
            hits = [c for a, d in pairs if _names_skill(a) for c in consts(d)]
        elif isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id == "Literal":
            members = [n for n in ast.walk(node.slice) if isinstance(n, ast.Constant)]
            if members and all(m.value in SKILL_NAMES for m in members):  # not HandSource's Literal
                hits = consts(node.slice)
        elif isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
            head = str(node.values[0].value)
            if any(head.startswith(f"{s}_") for s in SKILL_NAMES):
                found.append((node.lineno, head))
        found += [(c.lineno, str(c.value)) for c in hits]
    return found


def test_no_skill_name_is_spelled_outside_its_registry() -> None:
    bad = [
        f"{rel}:{line}: {name!r}"
        for rel, tree in _sources()
        if rel not in SKILL_HOMES
        for line, name in _skill_constants(tree)
    ]
    assert not bad, "skill names outside services/common/skills.py:\n" + "\n".join(bad)


def test_no_task_name_is_spelled_outside_its_registry() -> None:
    bad = [
        f"{rel}:{node.lineno}: {node.value!r}"
        for rel, tree in _sources()
        if rel not in TASK_HOMES and not rel.startswith("sim/tasks/")
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in TASK_NAMES
    ]
    assert not bad, "task names outside services/common/tasks.py:\n" + "\n".join(bad)


def test_the_scan_sees_what_it_forbids() -> None:
    """The detector itself: each forbidden form is found (so the two tests above cannot pass vacuously)."""
    code = (
        "def f(skill='hold'):\n"
        "    if skill == 'rotate': pass\n"
        "    g(skill='hold'); x: Literal['hold', 'rotate'] = y; preset = f'rotate_{axis}'\n"
        "    self.default_skill = 'hold'\n"
        "    hand_source = 'hold'; HandSource = Literal['vla', 'hold']\n"
    )
    assert sorted(_skill_constants(ast.parse(code))) == [
        (1, "hold"), (2, "rotate"), (3, "hold"), (3, "hold"), (3, "rotate"), (3, "rotate_"), (4, "hold"),
    ]  # fmt: skip
