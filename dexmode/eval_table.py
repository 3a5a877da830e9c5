"""The paper's Table II from ``dexmode eval vla --table`` cell reports: the variants, the paper's figures, and
pure renderers (report dict -> table2.json document -> Markdown, PNG).

A cell is one (variant, task) report of :func:`dexmode.eval_vla.evaluate`. In the document's ``cells`` a
missing task means "not evaluated" (rendered ``–``) and ``null`` means "not applicable" (``n/a``: IMCopilot
ablated on a task that hands no hand to IMCopilot).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from services.common.names import lookup
from services.common.tasks import PAPER_TASK_LABELS, PAPER_TASKS, task_info


@dataclass(frozen=True)
class Variant:
    """One row of Table II.

    Attributes:
        name: the ``--variant`` name.
        label: the row's label, as the paper names the method.
        ablation: the ``dexmode train vla --ablation`` that trains it.
        flags: the ``ModelConfig`` flags a checkpoint of it has set.
    """

    name: str
    label: str
    ablation: str
    flags: frozenset[str] = frozenset()


VARIANTS: Mapping[str, Variant] = MappingProxyType(
    {
        v.name: v
        for v in (  # the paper's row order, the full model last
            Variant("pi0", "π0", "pi0", frozenset({"no_force", "no_tactile"})),
            Variant("no_force", "MoDE-VLA w/o Force", "no_force", frozenset({"no_force"})),
            Variant("no_tactile", "MoDE-VLA w/o Tactile", "no_tactile", frozenset({"no_tactile"})),
            Variant("no_copilot", "MoDE-VLA w/o IMCopilot", "no_copilot", frozenset({"no_copilot"})),
            Variant("full", "MoDE-VLA", "none"),
        )
    }
)
"""Every variant, by ``--variant`` name, in the paper's row order."""

ABLATION_FLAGS = ("no_force", "no_tactile", "no_copilot")
"""The ``ModelConfig`` flags that tell the variants apart."""

TASK_LABELS = PAPER_TASK_LABELS
PCR_TASK = next(t for t in PAPER_TASKS if task_info(t).success == "peel")
"""The task whose PCR column Table II reports (the one judged by its peel)."""


def _paper(peel: float | None, pcr: float, tube: float | None, gear: float | None, charger: float | None,
           average: float | None) -> dict[str, Any]:  # fmt: skip
    sr = dict(zip(PAPER_TASKS, (peel, tube, gear, charger), strict=True))  # Table II's column order
    return {"success_rate": sr, "pcr": pcr, "average_success_rate": average}


PAPER: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {  # Table II of the paper, as fractions; its "/" (task failure) is 0.0, its "--" (not applicable) None
        "pi0": _paper(0.0, 0.08, 0.15, 0.40, 0.05, 0.15),
        "no_force": _paper(0.15, 0.48, 0.25, 0.45, 0.05, 0.23),
        "no_tactile": _paper(0.30, 0.70, 0.15, 0.45, 0.15, 0.26),
        "no_copilot": _paper(0.0, 0.25, None, None, None, None),
        "full": _paper(0.30, 0.73, 0.30, 0.60, 0.15, 0.34),
    }
)
"""The paper's figures per variant: SR per task, apple peeling's PCR (25 % steps), the reported average SR."""


def variant(name: str) -> Variant:
    """Look a variant up; a typo gets the closest names."""
    return lookup(VARIANTS, name, "variant")


def applicable(name: str, copilot_hand: str | None) -> bool:
    """Whether variant ``name`` is evaluated on a task whose IMCopilot hand is ``copilot_hand``."""
    return name != "no_copilot" or copilot_hand is not None  # without a copilot hand, no_copilot is the full model


def mismatched_flags(name: str, model_config: Mapping[str, Any]) -> str | None:
    """A one-line complaint when a checkpoint's ``model`` config does not have variant ``name``'s flags."""
    have = {f for f in ABLATION_FLAGS if model_config.get(f)}
    want = set(variant(name).flags)
    if have == want:
        return None
    return f"variant {name} expects {sorted(want) or 'no ablation flag'}, the checkpoint has {sorted(have) or 'none'}"


def cell_entry(report: Mapping[str, Any]) -> dict[str, Any]:
    """What ``table2.json`` keeps of one cell report (the per-trial list stays in the cell's file)."""
    keys = ("success_rate", "progress_mean", "pcr_mean", "pcr_25", "trials", "seed", "checkpoint")
    return {k: report[k] for k in keys if k in report}


def average_success(cells: Mapping[str, Any], tasks: Iterable[str]) -> float | None:
    """Mean SR over ``tasks`` when every one of them has an evaluated cell, else None."""
    tasks = list(tasks)
    if not tasks or not all(cells.get(t) for t in tasks):
        return None
    return round(sum(float(cells[t]["success_rate"]) for t in tasks) / len(tasks), 4)


def table_document(
    variants: Mapping[str, str],
    tasks: list[str],
    trials: int,
    seed: int,
    cells: Mapping[str, Mapping[str, Mapping[str, Any] | None]],
    command: str,
) -> dict[str, Any]:
    """The ``table2.json`` document.

    Args:
        variants: ``{variant: the --variant PATH}`` of the run.
        tasks: the run's tasks, in its order.
        cells: ``{variant: {task: cell report, or None where not applicable}}``; absent = not evaluated.
        command: the command line that made it.
    """
    order = [v for v in VARIANTS if v in variants]
    kept = {v: {t: (cell_entry(c) if c else None) for t, c in cells.get(v, {}).items()} for v in order}
    return {
        "variants": {v: {"label": VARIANTS[v].label, "checkpoint": variants[v]} for v in order},
        "tasks": list(tasks),
        "trials": trials,
        "seed": seed,
        "cells": kept,
        "averages": {v: average_success(kept[v], tasks) for v in order},
        "paper": {v: dict(PAPER[v]) for v in VARIANTS},
        "command": command,
    }


def columns(tasks: Iterable[str]) -> list[str]:
    """The table's task columns: the paper's four in its order, then any other task of the run."""
    return [*PAPER_TASKS, *(t for t in tasks if t not in PAPER_TASKS)]


def _pct(x: float | None, missing: str = "–") -> str:
    return missing if x is None else f"{x:.0%}"


def _our_row(doc: Mapping[str, Any], name: str, cols: list[str]) -> list[str]:
    if name not in doc["cells"]:
        return ["–"] * (len(cols) + 2)
    cells, out = doc["cells"][name], []
    for task in cols:
        if task in cells and cells[task] is None:
            out += ["n/a"] * (2 if task == PCR_TASK else 1)
            continue
        cell = cells.get(task) or {}
        out.append(_pct(cell.get("success_rate")))
        if task == PCR_TASK:
            out.append(_pct(cell.get("pcr_25")))
    na = any(cells.get(t, 0) is None for t in doc["tasks"])
    return [*out, _pct(doc["averages"].get(name), "n/a" if na else "–")]


def _paper_row(name: str, cols: list[str]) -> list[str]:
    paper, out = PAPER[name], []
    for task in cols:
        sr = paper["success_rate"].get(task, "absent")
        out.append("–" if sr == "absent" else _pct(sr, "n/a"))
        if task == PCR_TASK:
            out.append(_pct(paper["pcr"], "n/a"))
    return [*out, _pct(paper["average_success_rate"], "n/a")]


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def render_markdown(doc: Mapping[str, Any]) -> str:
    """``table2.md``: ours shaped like the paper's Table II, then the paper's figures in the same shape."""
    cols = columns(doc["tasks"])
    header = ["Method"]
    for task in cols:
        header.append(f"{TASK_LABELS.get(task, task)} SR")
        if task == PCR_TASK:
            header.append(f"{TASK_LABELS[task]} PCR")
    header.append("Average SR")
    label = {v.name: (f"**{v.label}**" if v.name == "full" else v.label) for v in VARIANTS.values()}
    ours = [[label[v], *_our_row(doc, v, cols)] for v in VARIANTS]
    paper = [[label[v], *_paper_row(v, cols)] for v in VARIANTS]
    last = doc["seed"] + doc["trials"] - 1
    lines = [
        "# Table II: MoDE-VLA and its ablations on the lockstep MuJoCo sim",
        "",
        f"{doc['trials']} trial{'s' * (doc['trials'] != 1)} per cell, seeds {doc['seed']}..{last}, through the real "
        "stack (REST episode, gRPC VLA and copilot, robot gateway).",
        "",
        *_markdown_table(header, ours),
        "",
        "The paper's Table II (real robot, 20 trials per cell), for reference:",
        "",
        *_markdown_table(header, paper),
        "",
        f"SR: success rate. PCR: peel completion ratio in the paper's 25 % steps (`pcr_25`), mean over trials. "
        f"Average SR: ours over {', '.join(doc['tasks'])}, the paper's over its four. –: not evaluated. "
        "n/a: not applicable (IMCopilot is used only on tasks that hand a hand to it). "
        "The paper's “/” (task failure) is shown as 0%.",
        "",
        f"Made by: `{doc['command']}`",
        "",
    ]
    return "\n".join(lines)


def render_png(doc: Mapping[str, Any], path: Path) -> Path:
    """``table2.png``: grouped bars (one per variant) per task SR, peeling's PCR and the average; the paper's
    figure, where it has one, as a black tick on the bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    groups: list[tuple[str, str, str]] = []  # (label, kind, task)
    for task in columns(doc["tasks"]):
        groups.append((f"{TASK_LABELS.get(task, task)}\nSR", "sr", task))
        if task == PCR_TASK:
            groups.append((f"{TASK_LABELS[task]}\nPCR", "pcr", task))
    groups.append(("Average\nSR", "avg", ""))
    names = list(VARIANTS)
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(1.6 * len(groups) + 2, 4.6))
    for i, name in enumerate(names):
        ours, paper = [], []
        for _, kind, task in groups:
            cell = (doc["cells"].get(name) or {}).get(task) or {}
            p = PAPER[name]
            if kind == "sr":
                ours.append(cell.get("success_rate"))
                paper.append(p["success_rate"].get(task))
            elif kind == "pcr":
                ours.append(cell.get("pcr_25"))
                paper.append(p["pcr"])
            else:
                ours.append(doc["averages"].get(name))
                paper.append(p["average_success_rate"])
        xs = [g + (i - (len(names) - 1) / 2) * width for g in range(len(groups))]
        bx = [x for x, y in zip(xs, ours, strict=True) if y is not None]  # no bar where not evaluated
        by = [100 * y for y in ours if y is not None]
        ax.bar(bx, by, width, color=f"C{i}")
        for x, y in zip(bx, by, strict=True):  # the value, so an evaluated 0 % reads apart from a missing bar
            ax.text(x, y + 1, f"{y:.0f}", ha="center", va="bottom", fontsize=6)
        px = [x for x, y in zip(xs, paper, strict=True) if y is not None]
        py = [100 * y for y in paper if y is not None]
        ax.scatter(px, py, marker="_", s=120, color="black", zorder=3)
    handles: list[Any] = [Patch(color=f"C{i}", label=VARIANTS[n].label) for i, n in enumerate(names)]
    handles.append(Line2D([], [], color="black", marker="_", linestyle="", markersize=10, label="paper"))
    ax.set_xticks(range(len(groups)), [g[0] for g in groups])
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(f"Table II on the sim: {doc['trials']} trials per cell (bars), the paper's figures (ticks)")
    ax.legend(handles=handles, fontsize=8, ncol=len(handles), loc="upper center", bbox_to_anchor=(0.5, -0.16))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
