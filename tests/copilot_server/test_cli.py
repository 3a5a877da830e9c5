"""``dexmode copilot skills``: the registry without a server, a server's own list with ``--target``."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from services.common.skills import SKILL_NAMES, SKILLS
from services.copilot_server.cli import ping_app


def test_skills_without_a_target_lists_the_registry() -> None:
    res = CliRunner().invoke(ping_app, ["skills", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)
    assert [r["name"] for r in rows] == list(SKILL_NAMES)
    for row in rows:
        spec = SKILLS[row["name"]]
        assert row["axes"] == list(spec.axes) and row["axis_agnostic"] == spec.axis_agnostic
        assert row["success"] == spec.success and row["success_text"] == spec.success_text
        assert row["description"] == spec.description


def test_skills_as_text_is_one_line_per_skill() -> None:
    res = CliRunner().invoke(ping_app, ["skills", "--text"])
    assert res.exit_code == 0, res.output
    assert [line.split("  ")[0] for line in res.output.splitlines()] == [f"name={n}" for n in SKILL_NAMES]
