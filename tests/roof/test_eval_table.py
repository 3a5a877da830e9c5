"""Table II's renderers on hand-made cell reports: averages, the paper's shape and figures, "–" and "n/a", the plot."""

from __future__ import annotations

from pathlib import Path

import pytest

from dexmode.eval_table import (
    PAPER,
    PAPER_TASKS,
    VARIANTS,
    applicable,
    average_success,
    mismatched_flags,
    render_markdown,
    render_png,
    table_document,
    variant,
)
from services.common.names import UnknownNameError


def _cell(sr: float, **extra: float) -> dict:
    return {"success_rate": sr, "progress_mean": sr, "trials": 20, "seed": 5000, "checkpoint": "ck",
            "per_trial": [{"seed": 5000}]} | extra  # fmt: skip


def _doc(tasks: list[str] | None = None) -> dict:
    cells = {
        "full": {
            "apple_peeling": _cell(0.3, pcr_mean=0.8, pcr_25=0.75),
            "tube_rearranging": _cell(0.3),
            "gear_assembling": _cell(0.6),
            "charger_plugging": _cell(0.15),
        },
        "pi0": {"apple_peeling": _cell(0.0, pcr_mean=0.1, pcr_25=0.05), "gear_assembling": _cell(0.4)},
        "no_copilot": {"apple_peeling": _cell(0.05, pcr_mean=0.3, pcr_25=0.25), "gear_assembling": None},
    }
    variants = {"full": "ck/full", "pi0": "ck/pi0", "no_copilot": "ck/nc"}
    return table_document(variants, tasks or list(PAPER_TASKS), 20, 5000, cells, "dexmode eval vla --table")


def test_the_document_by_hand() -> None:
    doc = _doc()
    assert list(doc["variants"]) == ["pi0", "no_copilot", "full"]  # the paper's row order, not the command's
    assert doc["averages"] == {"full": 0.3375, "pi0": None, "no_copilot": None}  # (30 + 30 + 60 + 15) / 4
    peel = {"success_rate": 0.3, "progress_mean": 0.3, "pcr_mean": 0.8, "pcr_25": 0.75, "trials": 20, "seed": 5000}
    assert doc["cells"]["full"]["apple_peeling"] == peel | {"checkpoint": "ck"}  # no per-trial list
    assert doc["cells"]["no_copilot"]["gear_assembling"] is None
    assert doc["paper"]["full"]["average_success_rate"] == 0.34 and doc["command"] == "dexmode eval vla --table"


def test_average_needs_every_task() -> None:
    assert average_success({"a": _cell(0.5), "b": _cell(0.0)}, ["a", "b"]) == 0.25
    assert average_success({"a": _cell(0.5)}, ["a", "b"]) is None
    assert average_success({"a": _cell(0.5), "b": None}, ["a", "b"]) is None


def test_the_papers_figures_are_table_two() -> None:
    for name, paper in PAPER.items():  # the reported average is the mean of the four SRs, rounded
        rates = list(paper["success_rate"].values())
        if None not in rates:
            assert abs(sum(rates) / 4 - paper["average_success_rate"]) <= 0.0051, name
    assert (PAPER["full"]["pcr"], PAPER["no_copilot"]["pcr"]) == (0.73, 0.25)
    averages = {n: p["average_success_rate"] for n, p in PAPER.items()}
    assert averages == {"pi0": 0.15, "no_force": 0.23, "no_tactile": 0.26, "no_copilot": None, "full": 0.34}


def test_markdown_is_shaped_like_table_two() -> None:
    md = render_markdown(_doc())
    header = "| Method | Apple Peeling SR | Apple Peeling PCR | Tube Rearr. SR | Gear Assem. SR | Charger Plug. SR |"
    header += " Average SR |"
    assert md.count(header) == 2  # ours, then the paper's
    ours, paper = md.split("The paper's Table II")
    rows = [line for line in ours.splitlines() if line.startswith("| ") and "Method" not in line]
    assert rows == [
        "| π0 | 0% | 5% | – | 40% | – | – |",
        "| MoDE-VLA w/o Force | – | – | – | – | – | – |",
        "| MoDE-VLA w/o Tactile | – | – | – | – | – | – |",
        "| MoDE-VLA w/o IMCopilot | 5% | 25% | – | n/a | – | n/a |",
        "| **MoDE-VLA** | 30% | 75% | 30% | 60% | 15% | 34% |",
    ]
    assert "| π0 | 0% | 8% | 15% | 40% | 5% | 15% |" in paper
    assert "| MoDE-VLA w/o Force | 15% | 48% | 25% | 45% | 5% | 23% |" in paper
    assert "| MoDE-VLA w/o Tactile | 30% | 70% | 15% | 45% | 15% | 26% |" in paper
    assert "| MoDE-VLA w/o IMCopilot | 0% | 25% | n/a | n/a | n/a | n/a |" in paper
    assert "| **MoDE-VLA** | 30% | 73% | 30% | 60% | 15% | 34% |" in paper
    assert "seeds 5000..5019" in md and "`dexmode eval vla --table`" in md


def test_a_task_outside_the_paper_gets_its_own_column() -> None:
    cells = {"full": {"tabletop_pick": _cell(0.5)}}
    doc = table_document({"full": "ck"}, ["tabletop_pick"], 1, 5000, cells, "cmd")
    md = render_markdown(doc)
    assert "| Charger Plug. SR | tabletop_pick SR | Average SR |" in md
    assert "| **MoDE-VLA** | – | – | – | – | – | 50% | 50% |" in md  # the average is over the run's tasks
    assert "| **MoDE-VLA** | 30% | 73% | 30% | 60% | 15% | – | 34% |" in md


def test_the_plot_is_a_png(tmp_path: Path) -> None:
    path = render_png(_doc(), tmp_path / "t" / "table2.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_variants_and_their_flags() -> None:
    assert [v.label for v in VARIANTS.values()][-1] == "MoDE-VLA"
    with pytest.raises(UnknownNameError, match=r"unknown variant 'ful'; did you mean 'full'\?"):
        variant("ful")
    assert mismatched_flags("pi0", {"no_force": True, "no_tactile": True, "no_copilot": False}) is None
    assert mismatched_flags("full", {"no_force": False}) is None
    assert mismatched_flags("no_force", {}) == "variant no_force expects ['no_force'], the checkpoint has none"
    assert applicable("no_copilot", None) is False and applicable("no_copilot", "left") and applicable("full", None)
