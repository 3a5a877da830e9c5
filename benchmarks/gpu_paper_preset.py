"""MoDE-VLA ``paper`` preset on one GPU: ms per chunk in each sampling mode, MoDE's overhead, memory.

    python benchmarks/gpu_paper_preset.py [--batch 1] [--steps 10] [--no-compile] [--out benchmarks/results]
    python benchmarks/gpu_paper_preset.py --merge-fleet FLEET.json     # after benchmarks/vla_fleet.py --json

Random weights (MoE output layers randomised so MoDE does real work), bf16, 3 views of 224², a 12-token prompt
(trimmed, so attention runs unmasked and SDPA may take its flash kernel), 10 Euler steps. Modes are those of
``services/vla_server/model/sampler.py``: ``eager``, ``compiled`` (torch.compile of the denoising step),
``cuda_graphs`` (the whole chunk replayed) and ``compiled+cuda_graphs``; timed round-robin, so a change in
clocks hits them alike. ``cached_ms_p50`` is the fastest mode's p50 (what a server runs with its flags on);
``mode_overhead_pct`` compares MoDE-VLA with its backbone (``no_force`` + ``no_tactile``) in that mode.

Writes ``<out>/gpu_<device>.json`` with ``device``, ``torch``, ``commit``, ``cached_ms_p50``,
``mode_overhead_pct`` and every mode's figures; ``--merge-fleet`` adds ``fleet: {"N": {p50_ms, p99_ms}}``.
Budgets (issue 20): ≤ 15 ms p50 on an H100 (≤ 12 ms on an H200); MoDE overhead ≤ 10 %.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from vla_latency import build, make_inputs, timeit  # noqa: E402

from services.vla_server.model import get_preset  # noqa: E402
from services.vla_server.model.sampler import ChunkSampler, SamplerOptions  # noqa: E402

BUDGET_MS = {"h100": 15.0, "h200": 12.0}
BUDGET_OVERHEAD_PCT = 10.0
PROMPT_TOKENS = 12


def commit() -> str:
    done = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    return done.stdout.strip() or "unknown"


def device_slug(name: str) -> str:
    """``NVIDIA H100 80GB HBM3`` → ``h100``: the results file's name."""
    m = re.search(r"\b([A-Z]\d{2,4}[A-Z]?)\b", name)
    return (m.group(1) if m else re.sub(r"\W+", "_", name)).lower()


def flash_usable(sampler: ChunkSampler, inputs: Any, noise: torch.Tensor, steps: int) -> bool | str:
    """Whether one eager chunk runs with SDPA restricted to its flash kernel."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    try:
        with sdpa_kernel(SDPBackend.FLASH_ATTENTION):
            sampler(inputs, noise, steps)
        return True
    except RuntimeError as e:
        return repr(e)[:200]


def merge_fleet(fleet_json: Path, out: Path) -> int:
    """Add ``fleet: {"N": {p50_ms, p99_ms}}`` (and the whole fleet report) to this device's results file."""
    name = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    path = out / f"gpu_{device_slug(name)}.json"
    fleet = json.loads(fleet_json.read_text().strip().splitlines()[-1])
    res = json.loads(path.read_text())
    res["fleet"] = {n: {"p50_ms": r["p50_ms"], "p99_ms": r["p99_ms"]} for n, r in fleet["fleet"].items()}
    res["fleet_detail"] = fleet
    res["budgets"]["fleet_16_p99_ms"] = {"value": res["fleet"].get("16", {}).get("p99_ms"), "budget": 100.0}
    path.write_text(json.dumps(res, indent=2) + "\n")
    print(f"merged the fleet into {path}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--no-compile", dest="compile", action="store_false", help="skip the compiled modes")
    p.add_argument("--merge-fleet", type=Path, help="only merge benchmarks/vla_fleet.py --json output into the file")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--device", default="cuda", help="cpu: a dry run of this script (e.g. --preset tiny)")
    args = p.parse_args()
    if args.merge_fleet:
        return merge_fleet(args.merge_fleet, args.out)
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        print("gpu_paper_preset: no CUDA device", file=sys.stderr)
        return 2
    if not cuda:
        torch.set_num_threads(1)
    torch.backends.cuda.matmul.allow_tf32 = True
    cfg = get_preset(args.preset)
    name = torch.cuda.get_device_name() if cuda else "cpu"
    slug = device_slug(name)
    res: dict[str, Any] = {"device": name, "torch": torch.__version__, "commit": commit(), "preset": args.preset}
    res |= {"batch": args.batch, "steps": args.steps, "dtype": "bfloat16", "views": cfg.num_views}

    model = build(cfg, args.device, torch.bfloat16)
    res["weights_mb"] = sum(t.numel() * t.element_size() for t in model.parameters()) / 2**20
    inputs, noise = make_inputs(cfg, args.batch, args.device)
    mask = torch.zeros_like(inputs.token_mask)
    mask[:, :PROMPT_TOKENS] = True
    inputs = dataclasses.replace(inputs, token_mask=mask, tokens=inputs.tokens * mask)

    modes = {"eager": SamplerOptions(), "cuda_graphs": SamplerOptions(cuda_graphs=True)}
    if args.compile:
        modes |= {"compiled": SamplerOptions(compile=True), "compiled+cuda_graphs": SamplerOptions(True, True)}
    samplers, setup_s = {}, {}
    for mode, opts in modes.items():
        t0 = time.perf_counter()
        try:
            samplers[mode] = ChunkSampler(model, opts)
            samplers[mode](inputs, noise, args.steps)  # compile / capture here, not in the timing
            setup_s[mode] = time.perf_counter() - t0
        except Exception as e:  # report, do not hide
            res[f"{mode}_error"] = repr(e)[:300]
            samplers.pop(mode, None)
    res["setup_s"] = setup_s
    if cuda:
        res["flash_attention"] = flash_usable(samplers["eager"], inputs, noise, args.steps)
        torch.cuda.reset_peak_memory_stats()
    with torch.inference_mode():
        fns = {m: (lambda s=s: s(inputs, noise, args.steps)) for m, s in samplers.items()}
        fns["prefill"] = lambda: model.prefill(inputs.trim_padding(), padded=False)
        timed = timeit(fns, args.iters, 3, cuda)
    if cuda:
        res["peak_sampling_mb"] = torch.cuda.max_memory_allocated() / 2**20
    res["modes"] = {m: {"p50_ms": t["p50"], "p90_ms": t["p90"]} for m, t in timed.items() if m != "prefill"}
    res["prefill_ms_p50"] = timed["prefill"]["p50"]
    best = min(res["modes"], key=lambda m: res["modes"][m]["p50_ms"])
    res["best_mode"], res["cached_ms_p50"] = best, res["modes"][best]["p50_ms"]

    backbone = build(dataclasses.replace(cfg, no_force=True, no_tactile=True), args.device, torch.bfloat16)
    pair = {"mode": samplers[best], "backbone": ChunkSampler(backbone, samplers[best].options)}
    pair["backbone"](inputs, noise, args.steps)
    with torch.inference_mode():
        both = timeit({k: (lambda s=s: s(inputs, noise, args.steps)) for k, s in pair.items()}, args.iters, 3, cuda)
    res["backbone_ms_p50"] = both["backbone"]["p50"]
    res["mode_overhead_pct"] = 100.0 * (both["mode"]["p50"] / both["backbone"]["p50"] - 1.0)
    if cuda:
        res["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    budget = BUDGET_MS.get(slug)
    res["budgets"] = {
        "chunk_ms_p50": {"value": res["cached_ms_p50"], "budget": budget},
        "mode_overhead_pct": {"value": res["mode_overhead_pct"], "budget": BUDGET_OVERHEAD_PCT},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"gpu_{slug}.json"
    path.write_text(json.dumps(res, indent=2) + "\n")
    for k, v in res.items():
        print(f"{k:<20} {v:.2f}" if isinstance(v, float) else f"{k:<20} {v}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
