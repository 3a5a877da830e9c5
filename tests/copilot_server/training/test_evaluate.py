"""The evaluation harness itself: each object's trials are independent of the objects evaluated before it."""

from __future__ import annotations

import json
from pathlib import Path

from services.copilot_server.training.evaluate import EvalOptions, run_eval


def test_an_objects_figures_do_not_depend_on_the_objects_evaluated_before_it(ckpt_root: Path) -> None:
    """The open-loop gait starts from each object's own grasp (it once replayed the first object's)."""
    base = EvalOptions(skill="rotate", trials=3, seconds=1.0, threads=1, teacher=False, root=ckpt_root)
    alone = run_eval(base.__class__(**{**base.__dict__, "objects": ("apple",)}), out=ckpt_root / "a.json")
    after = run_eval(base.__class__(**{**base.__dict__, "objects": ("pingpong", "apple")}), out=ckpt_root / "b.json")
    for method in ("policy", "baseline"):
        assert after[method]["apple"] == alone[method]["apple"], method


def test_an_evaluation_writes_to_out_and_rewrites_the_checkpoints_record_only_when_told(
    ckpt_root: Path, tmp_path: Path, monkeypatch
) -> None:
    from services.copilot_server.checkpoint import CHECKPOINT_ROOT

    shipped = {p: p.read_bytes() for p in CHECKPOINT_ROOT.rglob("*") if p.is_file()}
    monkeypatch.chdir(tmp_path)
    opts = EvalOptions(skill="rotate", objects=("tennis",), trials=1, seconds=0.5, threads=1, teacher=False)
    result = run_eval(opts)  # the shipped skill, default output
    assert json.loads((tmp_path / "out/eval/copilot/rotate/eval.json").read_text()) == result
    assert {p: p.read_bytes() for p in CHECKPOINT_ROOT.rglob("*") if p.is_file()} == shipped
    own = EvalOptions(**{**opts.__dict__, "root": ckpt_root, "axis": "z-"})
    run_eval(own, out=tmp_path / "mine.json", update_record=True)
    assert (tmp_path / "mine.json").is_file()
    assert json.loads((ckpt_root / "rotate" / "eval_z-.json").read_text())["meta"]["axis"] == "z-"
