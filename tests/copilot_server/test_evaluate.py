"""The evaluation harness itself: each object's trials are independent of the objects evaluated before it."""

from __future__ import annotations

from pathlib import Path

from services.copilot_server.evaluate import EvalOptions, run_eval


def test_an_objects_figures_do_not_depend_on_the_objects_evaluated_before_it(ckpt_root: Path) -> None:
    """The open-loop gait starts from each object's own grasp (it once replayed the first object's)."""
    base = EvalOptions(skill="rotate", trials=3, seconds=1.0, threads=1, teacher=False, root=ckpt_root)
    alone = run_eval(base.__class__(**{**base.__dict__, "objects": ("apple",)}), out=ckpt_root / "a.json")
    after = run_eval(base.__class__(**{**base.__dict__, "objects": ("pingpong", "apple")}), out=ckpt_root / "b.json")
    for method in ("policy", "baseline"):
        assert after[method]["apple"] == alone[method]["apple"], method
