"""The block-causal layout, the static KV cache and the samplers against the dense-mask implementation.

``data/dense_mask_golden.pt`` holds the outputs of the dense ``[b, q, k]`` mask implementation (commit de16bce,
before the rewrite) on the seeded tiny model and inputs below: three requests with different prompt lengths,
one with a missing camera (padding inside the prefix).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from services.vla_server.model.gemma import BlockCausal, KVCache
from services.vla_server.model.sampler import ChunkSampler, SamplerOptions, bucket

GOLDEN = Path(__file__).parent / "data" / "dense_mask_golden.pt"
ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def golden_case(tiny_model, make_inputs, make_noise):
    """The seeded tiny model (MoE outputs randomised), three requests, noise: the golden file's case."""
    inputs = make_inputs(tiny_model.config, b=3, seed=11)
    masks = inputs.image_masks.clone()
    masks[2, 1] = False
    return tiny_model, dataclasses.replace(inputs, image_masks=masks), make_noise(tiny_model.config, b=3, seed=12)


def test_block_layout_equals_the_dense_mask_implementation(golden_case):
    model, inputs, noise = golden_case
    golden = torch.load(GOLDEN)
    cached, counts = model.sample_actions_with_counts(inputs, noise=noise, num_steps=10)
    uncached = model.sample_actions(inputs, noise=noise, num_steps=10, use_cache=False)
    with torch.no_grad():
        v, _ = model.forward_velocity(inputs, noise, torch.tensor([0.9, 0.5, 0.1]))
    for name, got in (("cached", cached), ("uncached", uncached), ("velocity", v)):
        assert (got - golden[name]).abs().max().item() <= 1e-5, name
    assert torch.equal(counts, golden["counts"])


def test_dense_reference_path_agrees_with_blocks(golden_case):
    model, inputs, noise = golden_case
    t = torch.tensor([0.7, 0.3, 0.05])
    with torch.no_grad():
        blocks, _ = model.forward_velocity(inputs, noise, t)
        model.dense_attention = True
        dense, _ = model.forward_velocity(inputs, noise, t)
    torch.testing.assert_close(blocks, dense, atol=1e-5, rtol=0)


def test_bf16_within_the_stated_tolerance(golden_case):
    """bf16 weights and activations against fp32: max |Δ| ≤ 0.1 and mean |Δ| ≤ 0.01 on actions of scale ~1."""
    model, inputs, noise = golden_case
    ref = model.sample_actions(inputs, noise=noise)
    low = model.to(torch.bfloat16).sample_actions(inputs, noise=noise)
    err = (low - ref).abs()
    assert err.max().item() <= 0.1 and err.mean().item() <= 0.01


def test_an_unpadded_prompt_attends_without_any_mask(golden_case, monkeypatch):
    """One request's prompt padding is trimmed, so every SDPA call of the chunk gets no mask (flash-eligible)."""
    model, inputs, noise = golden_case
    one = inputs[0]
    masks = []
    sdpa = F.scaled_dot_product_attention

    def spy(*args, **kwargs):
        masks.append(kwargs.get("attn_mask"))
        return sdpa(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    got = model.sample_actions(one, noise=noise[:1])
    assert masks and all(m is None for m in masks)
    monkeypatch.setattr(F, "scaled_dot_product_attention", sdpa)
    torch.testing.assert_close(got, model.sample_actions(inputs, noise=noise)[:1], atol=1e-5, rtol=0)


def test_trim_padding_drops_only_columns_no_request_uses(tiny_cfg, make_inputs):
    cfg = tiny_cfg
    inputs = make_inputs(cfg, b=2)  # prompts of lt and lt - 3 tokens
    assert inputs.trim_padding() is inputs  # the first row uses every column
    short = dataclasses.replace(inputs, token_mask=inputs.token_mask.clone())
    short.token_mask[:, 10:] = False
    trimmed = short.trim_padding()
    assert trimmed.tokens.shape[1] == 10 and bool(trimmed.token_mask.all())


def test_the_kv_cache_is_static_across_denoising_steps(golden_case):
    model, inputs, noise = golden_case
    with torch.no_grad():
        cache = model.prefill(inputs)
        sp = inputs.images.shape[1] * model.config.vision.num_patches + inputs.tokens.shape[1]
        assert cache.kv.length == sp + 1 and cache.kv.capacity == sp + 1 + model.config.action_horizon
        ptrs = [k.data_ptr() for k in cache.kv.k]
        for t in (0.9, 0.5):
            model.denoise_step(inputs, cache, noise, torch.full((3,), t))
        assert [k.data_ptr() for k in cache.kv.k] == ptrs and cache.kv.length == sp + 1
    with pytest.raises(ValueError, match="overflow"):
        small = KVCache.empty(model.config.vlm, 1, 2, torch.float32, torch.device("cpu"))
        small.write(0, torch.zeros(1, 1, 3, 16), torch.zeros(1, 1, 3, 16))


def test_block_layout_checks_its_blocks():
    q = torch.zeros(1, 2, 4, 8)
    from services.vla_server.model.gemma import attention

    with pytest.raises(ValueError, match="do not cover"):
        attention(q, q[:, :1], q[:, :1], BlockCausal((3,)))


def test_cuda_graph_option_falls_back_to_eager_on_cpu(golden_case):
    model, inputs, noise = golden_case
    sampler = ChunkSampler(model, SamplerOptions(cuda_graphs=True))
    assert sampler.mode == "eager" and not sampler.graphs_on
    actions, counts = sampler(inputs, noise, 10)
    ref, ref_counts = model.sample_actions_with_counts(inputs, noise=noise)
    assert torch.equal(actions, ref) and torch.equal(counts, ref_counts)
    assert [bucket(n) for n in (1, 2, 3, 5, 8, 9)] == [1, 2, 4, 8, 8, 16]


def test_a_graphs_static_buffers_pad_to_the_bucket_and_take_new_rows(golden_case):
    """The CUDA-graph bookkeeping on the CPU: a 3-request chunk padded to its bucket of 4 (the last request
    repeated, fresh buffers), then a 2-request chunk written over the first rows, the rest untouched."""
    from services.vla_server.model.sampler import _Chunk

    _, inputs, noise = golden_case
    weight = torch.rand(3, noise.shape[1])
    static = _Chunk(inputs, noise, noise * 0.5, weight).padded_to(4)
    assert static.inputs.batch_size == 4 and static.noise.data_ptr() != noise.data_ptr()
    assert torch.equal(static.inputs.images[3], inputs.images[2]) and torch.equal(static.prefix_weight[3], weight[2])
    _Chunk(inputs[:2], -noise[:2], noise[:2], weight[:2]).copy_into(static)
    assert torch.equal(static.noise[:2], -noise[:2]) and torch.equal(static.noise[2], noise[2])
    assert torch.equal(static.prefix[:2], noise[:2]) and torch.equal(static.prefix[3], noise[2] * 0.5)


COMPILE_CHECK = textwrap.dedent(
    """
    import sys, torch
    sys.path.insert(0, "benchmarks")
    torch.set_num_threads(1)
    from vla_latency import make_inputs
    from services.vla_server.model import build_model
    from services.vla_server.model.sampler import ChunkSampler, SamplerOptions
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    with torch.no_grad():
        model.mode.moe.w_out.normal_(0, 0.2)
    inputs, noise = make_inputs(model.config, 3, "cpu")
    ref, ref_counts = model.sample_actions_with_counts(inputs, noise=noise)
    sampler = ChunkSampler(model, SamplerOptions(compile=True))
    for _ in range(2):
        got, counts = sampler(inputs, noise, 10)
    assert sampler.mode == "compiled", sampler.mode
    assert torch.equal(counts, ref_counts)
    print((got - ref).abs().max().item())
    """
)


def test_compiled_denoising_step_equals_eager():
    """``torch.compile`` on the CPU (inductor, C++), in a child process: the shape-checking hook these tests
    install does not trace under dynamo."""
    out = subprocess.run([sys.executable, "-c", COMPILE_CHECK], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.split()[-1]) <= 1e-5


@pytest.mark.gpu
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("compiled", [False, True])
def test_cuda_graph_replay_equals_eager(batch, compiled, tiny_model, make_inputs, make_noise):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    model = tiny_model.cuda()
    noise = make_noise(model.config, b=batch).cuda()
    sampler = ChunkSampler(model, SamplerOptions(compile=compiled, cuda_graphs=True))
    for seed in (3, 4):  # the second replays the captured graph on new inputs
        inputs = make_inputs(model.config, b=batch, seed=seed).to("cuda")
        ref, ref_counts = model.sample_actions_with_counts(inputs, noise=noise)
        got, counts = sampler(inputs, noise, 10)
        torch.testing.assert_close(got, ref, atol=1e-4, rtol=0)
        assert torch.equal(counts, ref_counts)
    assert sampler.captured == 1 and "cuda_graphs" in sampler.mode
