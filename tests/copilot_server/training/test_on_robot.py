"""``dexmode eval copilot --on-robot``: the shipped skills on the whole robot, through a real copilot server."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from services.copilot_server.cli import eval_app
from services.copilot_server.training.on_robot import OnRobotOptions, hold_pose, run_on_robot


def test_left_hand_rotate_in_the_peeling_pose_turns_the_apple_the_asked_way():
    """4 s of left-hand ``rotate`` on the apple: counter-clockwise for ``z+``, clockwise for ``z−``, in the
    peeling pose, over a started server's Control stream; the grasp alone does not turn it."""
    for axis in ("z+", "z-"):
        res = run_on_robot(OnRobotOptions(skill="rotate", hand="left", axis=axis, trials=1, objects=("apple",),
                                          seconds=4.0))  # fmt: skip
        policy, baseline = res["policy"]["apple"], res["baseline"]["apple"]
        assert policy["drop_rate"] == 0.0 and policy["rad_per_s"] > 0.15, (axis, policy)
        assert abs(baseline["rad_per_s"]) < 0.05
        assert policy["success_rate"] == 0.0  # 4 s cannot reach 2π at this speed: the rule is applied
        assert set(res["policy"]) == {"apple", "overall"} and res["hand"] == "left" and res["on_robot"]


def test_the_right_hold_pose_mirrors_the_left():
    left, right = hold_pose("left"), hold_pose("right")
    assert np.allclose(np.abs(left), np.abs(right)) and (np.sign(left) != np.sign(right)).sum() == 4


def test_on_robot_cli_runs_and_refuses_an_unknown_hand(tmp_path):
    out = tmp_path / "eval.json"
    args = ["--skill", "hold", "--hand", "right", "--on-robot", "--trials", "1", "--objects", "tennis", "--json"]
    res = CliRunner().invoke(eval_app, [*args, "--out", str(out), "--no-baseline"])
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    assert result["policy"]["tennis"]["trials"] == 1 and "baseline" not in result
    bad = CliRunner().invoke(eval_app, ["--hand", "middle", "--on-robot"])
    assert bad.exit_code == 2 and "unknown hand 'middle'" in bad.output


@pytest.mark.parametrize("skill", ["rotat"])
def test_an_unknown_skill_is_refused_before_anything_starts(skill):
    from services.common.errors import ValidationError

    with pytest.raises(ValidationError, match="rotate"):
        run_on_robot(OnRobotOptions(skill=skill, trials=1))
