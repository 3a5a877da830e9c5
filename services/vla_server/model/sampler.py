"""How a served model samples its chunks: eager, a compiled denoising step, and CUDA graphs of whole chunks.

    sampler = ChunkSampler(model, SamplerOptions(compile=True, cuda_graphs=True))
    actions, counts = sampler(inputs, noise, num_steps=10)       # = model.sample_actions_with_counts(...)

- **eager**: ``ModeVLA.sample_actions_with_counts``; the reference.
- **compile**: the denoising step (the part run ``num_steps`` times) through ``torch.compile`` at static shapes.
- **cuda_graphs**: one CUDA graph per (batch bucket, prompt length, padding, steps, RTC) captures the whole
  chunk (prefill, the static KV cache, every Euler step); a call copies its inputs into the graph's static
  buffers and replays it, so the CPU launches one graph instead of hundreds of kernels. A batch is padded up
  to its bucket (1, 2, 4, 8, …) by repeating its last request, whose rows are dropped from the answer, so a
  few graphs serve every batch size. The request's answer does not depend on its batch-mates (the model has
  no cross-batch op in eval), so padding changes nothing.

Where CUDA is absent, ``cuda_graphs`` falls back to the eager loop (``mode`` says what runs), so the same
configuration runs in CPU tests.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from services.vla_server.model.observation import ModelInputs
from services.vla_server.model.pi0 import ModeVLA

log = logging.getLogger(__name__)

GraphKey = tuple[int, int, bool, int, bool]
"""(batch bucket, token columns, prefix padded, Euler steps, with an RTC prefix)."""


@dataclass(frozen=True)
class SamplerOptions:
    """Attributes:
    compile: ``torch.compile`` the denoising step (minutes of compilation for ``paper`` on first use).
    cuda_graphs: replay whole chunks as CUDA graphs (CUDA only; elsewhere the eager loop runs).
    """

    compile: bool = False
    cuda_graphs: bool = False


def bucket(n: int) -> int:
    """The smallest power of two ≥ n: the batch size a graph is captured at."""
    return 1 << max(0, n - 1).bit_length()


@dataclass
class _Chunk:
    """What one chunk is sampled from: the inputs, the noise and the RTC prefix (both or neither)."""

    inputs: ModelInputs
    noise: Tensor
    prefix: Tensor | None = None
    prefix_weight: Tensor | None = None

    def tensors(self) -> list[Tensor | None]:
        inputs = [getattr(self.inputs, f.name) for f in fields(ModelInputs)]
        return [*inputs, self.noise, self.prefix, self.prefix_weight]

    def padded_to(self, size: int) -> _Chunk:
        """New buffers of ``size`` rows, the last request repeated: a captured graph's own static inputs."""
        pad = {f.name: _pad_rows(getattr(self.inputs, f.name), size) for f in fields(ModelInputs)}
        rtc = [None if x is None else _pad_rows(x, size) for x in (self.prefix, self.prefix_weight)]
        return _Chunk(dataclasses.replace(self.inputs, **pad), _pad_rows(self.noise.float(), size), *rtc)

    def copy_into(self, static: _Chunk) -> None:
        """Write this chunk's rows over the first rows of ``static``'s buffers."""
        for src, dst in zip(self.tensors(), static.tensors(), strict=True):
            if src is not None and dst is not None:
                dst[: src.shape[0]].copy_(src)


@dataclass
class _Graph:
    graph: torch.cuda.CUDAGraph
    static: _Chunk
    actions: Tensor
    counts: Tensor


class ChunkSampler:
    """Samples ``(actions [b, H, 64] float32, expert counts [b, E])`` the way ``options`` ask.

    Args:
        model: the model, in eval mode, on its device.
        options: compile and/or CUDA graphs.
    """

    def __init__(self, model: ModeVLA, options: SamplerOptions | None = None) -> None:
        self.model = model
        self.options = options or SamplerOptions()
        self.device = next(model.parameters()).device
        self._graphs: dict[GraphKey, _Graph] = {}
        self._pool: Any = None  # one memory pool for every graph: they replay one at a time
        self._step: Callable[..., Any] | None = None
        if self.options.compile:
            self._step = torch.compile(model.denoise_step, dynamic=False)
        self.graphs_on = self.options.cuda_graphs and self.device.type == "cuda"
        if self.options.cuda_graphs and not self.graphs_on:
            log.warning("cuda_graphs asked for on %s: no CUDA, sampling eagerly", self.device)

    @property
    def mode(self) -> str:
        """What actually runs: ``eager``, ``compiled``, ``cuda_graphs`` or ``compiled+cuda_graphs``."""
        parts = [p for p, on in (("compiled", self._step is not None), ("cuda_graphs", self.graphs_on)) if on]
        return "+".join(parts) or "eager"

    @property
    def captured(self) -> int:
        """Graphs captured so far."""
        return len(self._graphs)

    def __call__(
        self,
        inputs: ModelInputs,
        noise: Tensor,
        num_steps: int = 10,
        prefix: Tensor | None = None,
        prefix_weight: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        if (prefix is None) != (prefix_weight is None):
            raise ValueError("prefix and prefix_weight go together")
        with torch.inference_mode():
            inputs = inputs.trim_padding()
            padded = not (bool(inputs.image_masks.all()) and bool(inputs.token_mask.all()))
            if not self.graphs_on:
                return self.model.integrate(
                    inputs, noise.float(), num_steps, prefix=prefix, prefix_weight=prefix_weight,
                    padded=padded, denoise=self._step,
                )  # fmt: skip
            return self._replay(_Chunk(inputs, noise, prefix, prefix_weight), num_steps, padded)

    # --- CUDA graphs -------------------------------------------------------------------------------

    def _replay(self, chunk: _Chunk, num_steps: int, padded: bool) -> tuple[Tensor, Tensor]:
        b = chunk.inputs.batch_size
        size = bucket(b)
        key: GraphKey = (size, chunk.inputs.tokens.shape[1], padded, num_steps, chunk.prefix is not None)
        g = self._graphs.get(key)
        if g is None:
            g = self._graphs[key] = self._capture(chunk.padded_to(size), num_steps, padded)
            log.info("captured a CUDA graph", extra={"batch": size, "tokens": key[1], "steps": num_steps})
        chunk.copy_into(g.static)
        g.graph.replay()
        return g.actions[:b].clone(), g.counts[:b].clone()

    def _capture(self, static: _Chunk, num_steps: int, padded: bool) -> _Graph:
        """Warm up on a side stream (lazy init, compilation, cuBLAS workspaces), then capture one chunk whose inputs
        are ``static``'s buffers."""

        def run() -> tuple[Tensor, Tensor]:
            return self.model.integrate(
                static.inputs, static.noise, num_steps, prefix=static.prefix, prefix_weight=static.prefix_weight,
                padded=padded, denoise=self._step,
            )  # fmt: skip

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                run()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        if self._pool is None:
            self._pool = torch.cuda.graph_pool_handle()
        with torch.cuda.graph(graph, pool=self._pool):  # outputs are cloned at once, so graphs may share it
            actions, counts = run()
        return _Graph(graph, static, actions, counts)


def _pad_rows(x: Tensor, size: int) -> Tensor:
    """``x`` with its last row repeated up to ``size`` rows (a clone: the graph's own buffer)."""
    extra = size - x.shape[0]
    return torch.cat([x, x[-1:].expand(extra, *x.shape[1:])]) if extra else x.clone()
