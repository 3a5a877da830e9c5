"""MoDE-VLA latency per action chunk: KV-cached vs uncached sampling, MoDE vs backbone only, peak memory.

    .venv/bin/python benchmarks/vla_latency.py --preset tiny --device cpu --json
    .venv/bin/python benchmarks/vla_latency.py --preset paper --device cuda --json   # + bf16, compile, CUDA graph

Random weights; the MoE experts' output layers are randomised too so MoDE does real work. "backbone" is
the same config with ``no_force`` and ``no_tactile`` (no MoDE at all). Budgets (DESIGN §10): cached ≥ 3×
uncached; MoDE overhead ≤ 10 %.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from services.vla_server.model import ModelInputs, ModeVLA, get_preset  # noqa: E402


def make_inputs(cfg, batch: int, device: str, seed: int = 0) -> tuple[ModelInputs, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s, nv, lt = cfg.vision.image_size, cfg.num_views, cfg.max_token_len
    cpu = {"generator": g, "device": "cpu"}
    inputs = ModelInputs(
        images=torch.rand(batch, nv, 3, s, s, **cpu) * 2 - 1,
        image_masks=torch.ones(batch, nv, dtype=torch.bool, device="cpu"),
        tokens=torch.randint(0, min(cfg.vocab_size, 259), (batch, lt), **cpu),
        token_mask=torch.ones(batch, lt, dtype=torch.bool, device="cpu"),
        state=torch.randn(batch, cfg.state_dim, **cpu),
        force=torch.randn(batch, cfg.force_dim, **cpu),
        tactile=torch.randn(batch, cfg.tactile_dim, **cpu),
    ).to(device)
    noise = torch.randn(batch, cfg.action_horizon, cfg.action_dim, **cpu).to(device)
    return inputs, noise


def build(cfg, device: str, dtype: torch.dtype) -> ModeVLA:
    with torch.device(device):
        model = ModeVLA(cfg)
    if model.mode is not None:
        with torch.no_grad():
            model.mode.moe.w_out.normal_(0, 0.02)
    return model.to(dtype).eval()


def _stats(ts: list[float]) -> dict[str, float]:
    ts = sorted(ts)
    return {"p50": statistics.median(ts), "p90": ts[min(len(ts) - 1, int(round(0.9 * (len(ts) - 1))))]}


CLOCK = time.perf_counter


def timeit(fns: dict[str, Callable[[], object]], iters: int, warmup: int, cuda: bool) -> dict[str, dict[str, float]]:
    """Time several variants round-robin, so background load hits them all alike; ms per call."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            if cuda:
                torch.cuda.synchronize()
            t0 = CLOCK()
            fn()
            if cuda:
                torch.cuda.synchronize()
            ts[name].append((CLOCK() - t0) * 1e3)
    return {k: _stats(v) for k, v in ts.items()}


def chunk_flops(cfg, steps: int) -> dict[str, float]:
    """Analytical FLOPs per chunk (batch 1) on the meta device, MoDE vs backbone; the GPU routing path."""
    from torch.utils.flop_counter import FlopCounterMode

    res = {}
    for name, c in (("mode", cfg), ("backbone", dataclasses.replace(cfg, no_force=True, no_tactile=True))):
        with torch.device("meta"):
            model = ModeVLA(c).eval()
            inputs, noise = make_inputs(c, 1, "meta")
            counter = FlopCounterMode(display=False)
            with counter:
                model.sample_actions(inputs, noise=noise, num_steps=steps)
        res[f"gflop_{name}"] = counter.get_total_flops() / 1e9
    res["flop_overhead_pct"] = 100.0 * (res["gflop_mode"] / res["gflop_backbone"] - 1.0)
    return res


def peak_mem_mb(cuda: bool) -> float:
    if cuda:
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def run(args: argparse.Namespace) -> dict:
    global CLOCK
    cuda = args.device == "cuda"
    if args.clock == "process" and not cuda:
        CLOCK = time.process_time  # CPU time of this (single-threaded) process: robust to a busy machine
    if not cuda:
        torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    inputs, noise = make_inputs(cfg, args.batch, args.device)
    it, wu, steps = args.iters, args.warmup, args.steps
    out: dict = {"preset": args.preset, "device": args.device, "batch": args.batch, "steps": steps}
    out["threads"] = torch.get_num_threads() if not cuda else None
    out["clock"] = "wall" if cuda else args.clock
    if cuda:
        out["gpu"] = torch.cuda.get_device_name()
        torch.backends.cuda.matmul.allow_tf32 = True

    model = build(cfg, args.device, torch.float32 if not cuda or args.fp32 else torch.bfloat16)
    backbone = build(dataclasses.replace(cfg, no_force=True, no_tactile=True), args.device, model.dtype)
    out["dtype"] = str(model.dtype).replace("torch.", "")
    out |= chunk_flops(cfg, steps)

    def sample(m: ModeVLA, cache: bool = True) -> Callable[[], object]:
        return lambda: m.sample_actions(inputs, noise=noise, num_steps=steps, use_cache=cache)

    with torch.no_grad():
        r = timeit(
            {
                "cached": sample(model),
                "backbone": sample(backbone),
                "uncached": sample(model, cache=False),
                "prefill": lambda: model.prefill(inputs),
            },
            it,
            wu,
            cuda,
        )
    cached, bb, uncached, prefill = r["cached"], r["backbone"], r["uncached"], r["prefill"]
    out |= {
        "cached_ms_p50": cached["p50"],
        "cached_ms_p90": cached["p90"],
        "uncached_ms_p50": uncached["p50"],
        "uncached_ms_p90": uncached["p90"],
        "mode_ms_p50": cached["p50"],
        "mode_ms_p90": cached["p90"],
        "backbone_ms_p50": bb["p50"],
        "backbone_ms_p90": bb["p90"],
        "prefill_ms_p50": prefill["p50"],
        "cache_speedup": uncached["p50"] / cached["p50"],
        "mode_overhead_pct": 100.0 * (cached["p50"] / bb["p50"] - 1.0),
    }
    if cuda and args.variants:
        out |= cuda_variants(model, inputs, noise, steps, it, wu)
    out["peak_mem_mb"] = peak_mem_mb(cuda)
    return out


def cuda_variants(model: ModeVLA, inputs: ModelInputs, noise: torch.Tensor, steps: int, it: int, wu: int) -> dict:
    """The server's other sampling modes (``model/sampler.py``): whole-chunk CUDA graphs, compiled step, both."""
    from services.vla_server.model.sampler import ChunkSampler, SamplerOptions

    res: dict = {}
    for name, opts in (("cuda_graph", SamplerOptions(cuda_graphs=True)), ("compile", SamplerOptions(compile=True)),
                       ("compile_cuda_graph", SamplerOptions(compile=True, cuda_graphs=True))):  # fmt: skip
        try:
            sampler = ChunkSampler(model, opts)
            t = timeit({"s": lambda s=sampler: s(inputs, noise, steps)}, it, max(wu, 3), True)["s"]
            res |= {f"{name}_ms_p50": t["p50"], f"{name}_ms_p90": t["p90"]}
        except Exception as e:  # report, do not hide
            res[f"{name}_error"] = repr(e)[:300]
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="CPU threads (set explicitly: shared cores)")
    p.add_argument("--fp32", action="store_true", help="CUDA: time fp32 instead of bf16")
    p.add_argument("--no-variants", dest="variants", action="store_false", help="CUDA: skip graph/compile")
    p.add_argument("--clock", default="wall", choices=["wall", "process"], help="CPU: wall or process CPU time")
    p.add_argument("--json", action="store_true")
    p.add_argument("--flops-only", action="store_true", help="only the analytical FLOPs (any preset, no weights)")
    args = p.parse_args()
    res = {"preset": args.preset, **chunk_flops(get_preset(args.preset), args.steps)} if args.flops_only else run(args)
    if args.json:
        print(json.dumps(res))
        return
    for k, v in res.items():
        print(f"{k:<22} {v:.2f}" if isinstance(v, float) else f"{k:<22} {v}")


if __name__ == "__main__":
    main()
