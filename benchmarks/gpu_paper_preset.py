"""MoDE-VLA ``paper`` preset on one GPU: random weights, bf16, 3 views of 224², 10 Euler steps.

    .venv/bin/python benchmarks/gpu_paper_preset.py [--json] [--compile] [--batch 1]

Prints ms per action chunk (eager KV-cached, eager backbone-only, uncached, whole-chunk CUDA graph and,
with ``--compile``, torch.compile) and GPU memory (weights, peak during sampling). Goal on an H100:
≤ 15 ms per chunk (DESIGN §10 budget: ≤ 20 ms). Needs ~30 GB of GPU memory (two bf16 models plus the
fp32 construction of the first).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from vla_latency import build, cuda_graph_sampler, make_inputs, timeit  # noqa: E402

from services.vla_server.model import get_preset  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compile time)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if not torch.cuda.is_available():
        print("gpu_paper_preset: no CUDA device", file=sys.stderr)
        return 2
    torch.backends.cuda.matmul.allow_tf32 = True
    cfg = get_preset(args.preset)
    dev, steps, it = "cuda", args.steps, args.iters
    res: dict = {"preset": args.preset, "gpu": torch.cuda.get_device_name(), "batch": args.batch, "steps": steps}
    res["torch"] = torch.__version__

    model = build(cfg, dev, torch.bfloat16)
    torch.cuda.empty_cache()
    res["weights_mb"] = torch.cuda.memory_allocated() / 2**20
    inputs, noise = make_inputs(cfg, args.batch, dev)

    def chunk(m=model, cache=True):
        return lambda: m.sample_actions(inputs, noise=noise, num_steps=steps, use_cache=cache)

    with torch.no_grad():
        torch.cuda.reset_peak_memory_stats()
        r = timeit({"cached": chunk(), "uncached": chunk(cache=False)}, it, 3, True)
        res["peak_sampling_mb"] = torch.cuda.max_memory_allocated() / 2**20
        res |= {f"{k}_ms_{q}": v[q] for k, v in r.items() for q in ("p50", "p90")}
        res["prefill_ms_p50"] = timeit({"p": lambda: model.prefill(inputs)}, it, 3, True)["p"]["p50"]
        try:
            replay = cuda_graph_sampler(model, inputs, noise, steps)
            g = timeit({"g": replay}, it, 3, True)["g"]
            res |= {"cuda_graph_ms_p50": g["p50"], "cuda_graph_ms_p90": g["p90"]}
        except Exception as e:  # report, do not hide
            res["cuda_graph_error"] = repr(e)[:300]
        backbone = build(dataclasses.replace(cfg, no_force=True, no_tactile=True), dev, torch.bfloat16)
        both = timeit({"mode": chunk(), "backbone": chunk(backbone)}, it, 3, True)
        res |= {"mode_ms_p50": both["mode"]["p50"], "backbone_ms_p50": both["backbone"]["p50"]}
        res["mode_overhead_pct"] = 100.0 * (both["mode"]["p50"] / both["backbone"]["p50"] - 1.0)
        del backbone
        if args.compile:
            try:
                model.denoise_step = torch.compile(model.denoise_step, dynamic=False)  # type: ignore[method-assign]
                model.prefill = torch.compile(model.prefill, dynamic=False)  # type: ignore[method-assign]
                c = timeit({"c": chunk()}, it, 3, True)["c"]
                res |= {"compile_ms_p50": c["p50"], "compile_ms_p90": c["p90"]}
            except Exception as e:
                res["compile_error"] = repr(e)[:300]
    res["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:<22} {v:.2f}" if isinstance(v, float) else f"{k:<22} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
