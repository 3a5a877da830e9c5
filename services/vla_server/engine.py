"""The VLA serving core: validate → queue → dynamic batch → normalise → sample → unnormalise → split.

(DESIGN §1, §3.) Normalisation uses the stats a checkpoint carries (``services/vla_server/normalize.py``),
so the server undoes exactly what training did; random-weight presets use the identity.

One engine per device. The gRPC servicer and the openpi websocket both call the same engine,
and so can any Python code in-process:

    engine = VlaEngine.load("tiny")
    async with engine:                                   # warm-up, then the batch loop runs
        chunk = await engine.infer(observation, seed=7)  # ActionChunk [50, 64]

Batching follows Triton / Ray Serve (``batching.py``): a batch closes at ``max_batch`` requests or
``max_queue_delay_ms`` after its first request arrived, whichever comes first. Every request
brings its own noise (drawn from its own seed), so a batched answer equals the answer the same
request gets alone. Requests whose deadline passed while queued are dropped before compute.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import secrets
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from prometheus_client import Counter, Gauge, Histogram

from services.common import embodiment as emb
from services.common.errors import UnavailableError, ValidationError
from services.common.types import ActionChunk, Observation
from services.common.vla_values import VlaMetadata, synthetic_observation
from services.vla_server.batching import DynamicBatcher, Pending
from services.vla_server.normalize import NormStats
from services.vla_server.rtc import ChunkPrefix, batch_prefixes

log = logging.getLogger(__name__)

BATCH_SIZE = Histogram("dexmode_vla_batch_size", "Requests per model call", buckets=(1, 2, 4, 8, 16, 32, 64))
QUEUE_DEPTH = Gauge("dexmode_vla_queue_depth", "Requests waiting for a batch")
QUEUE_SECONDS = Histogram(
    "dexmode_vla_queue_seconds",
    "Time a request waited before compute",
    buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0),
)
INFER_SECONDS = Histogram(
    "dexmode_vla_infer_seconds",
    "Model call latency (one batch)",
    buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0),
)
MODEL_CALLS = Counter("dexmode_vla_model_calls_total", "Batched model calls")
DROPPED = Counter("dexmode_vla_dropped_total", "Requests dropped before compute", ["reason"])

ResizePolicy = Literal["exact", "pad"]
RESIZE_POLICIES: tuple[str, ...] = ("exact", "pad")


@dataclass(frozen=True)
class EngineConfig:
    """How the engine batches and what it accepts.

    Attributes:
        max_batch: most requests in one model call (1 turns batching off).
        max_queue_delay_ms: longest a batch waits for company after its first request arrived.
        max_queue: requests allowed to wait; beyond that new ones get UnavailableError (backpressure).
        default_num_steps: Euler steps when a request asks for 0.
        max_num_steps: most Euler steps a request may ask for.
        max_prompt_chars: longest prompt accepted (the model then truncates to its token budget, as openpi).
        resize: ``exact`` rejects frames that are not 224×224; ``pad`` accepts any size, which the
            model's preprocessing resizes keeping the aspect ratio and pads with black (openpi's
            ``resize_with_pad``). Either way frames then go to the preset's vision size the same way.
        warmup: run one batch at start so the first real request does not pay for lazy init.
        compile: ``torch.compile`` the denoising step (``model/sampler.py``); compiles on warm-up.
        cuda_graphs: replay whole chunks as CUDA graphs, one per batch bucket and prompt length (CUDA only;
            on CPU the eager loop runs and a warning says so); warm-up captures the buckets up to
            ``max_batch`` for the synthetic prompt, other prompt lengths on first sight.
    """

    max_batch: int = 8
    max_queue_delay_ms: float = 2.0
    max_queue: int = 256
    default_num_steps: int = 10
    max_num_steps: int = 100
    max_prompt_chars: int = 512
    resize: ResizePolicy = "exact"
    warmup: bool = True
    compile: bool = False
    cuda_graphs: bool = False

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if self.max_queue_delay_ms < 0:
            raise ValueError(f"max_queue_delay_ms must be >= 0, got {self.max_queue_delay_ms}")
        if self.resize not in RESIZE_POLICIES:
            raise ValueError(f"resize must be one of {RESIZE_POLICIES}, got {self.resize!r}")


@dataclass(frozen=True)
class Timing:
    """Where one request's time went, in ms (``batch_size``: requests in its model call)."""

    queue_ms: float
    infer_ms: float
    total_ms: float
    batch_size: int


@dataclass(frozen=True)
class InferResult:
    chunk: ActionChunk
    timing: Timing


class VlaEngine:
    """Validates, queues, batches and samples MoDE-VLA action chunks on one device.

    Args:
        model: a ``ModeVLA``, sampled through :class:`~services.vla_server.model.sampler.ChunkSampler`.
        tokenizer: from ``make_tokenizer(model.config)``.
        device: where the model lives.
        config: batching and validation settings.
        checkpoint_id: reported in every answer and in metadata.
        preset: the preset name the model was built from.
        norm: normalisation stats the model was trained with (state/force/tactile in, actions out);
            None = identity (random-weight presets).
    """

    def __init__(
        self,
        model: Any,
        tokenizer: Any,
        *,
        device: str | torch.device = "cpu",
        config: EngineConfig | None = None,
        checkpoint_id: str = "",
        preset: str = "",
        norm: NormStats | None = None,
    ) -> None:
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.device = torch.device(device)
        self.config = config or EngineConfig()
        self.checkpoint_id = checkpoint_id
        self.preset = preset
        self.horizon = int(model.config.action_horizon)
        self.norm = None if norm is None or _is_identity(norm) else norm
        from services.vla_server.model.sampler import ChunkSampler, SamplerOptions  # the model package, lazily

        self.sampler = ChunkSampler(self.model, SamplerOptions(self.config.compile, self.config.cuda_graphs))
        self.model_calls = 0
        """Batched model calls served (warm-up excluded); tests compare it with the number of requests."""
        self.ready = False
        self._lock = threading.Lock()
        self._worker: ThreadPoolExecutor | None = None
        self._queue: asyncio.Queue[Pending | None] | None = None
        self._loop_task: asyncio.Task[None] | None = None
        self._accepting = False

    @property
    def _executor(self) -> ThreadPoolExecutor:
        """The one worker thread that runs the model (made on first use, again after :meth:`stop`)."""
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vla-engine")
        return self._worker

    # --- construction ----------------------------------------------------------------------

    @classmethod
    def load(
        cls,
        preset: str = "tiny",
        checkpoint: str | None = None,
        *,
        device: str = "cpu",
        dtype: str = "auto",
        config: EngineConfig | None = None,
        seed: int = 0,
        **overrides: Any,
    ) -> VlaEngine:
        """Build from a checkpoint directory, or from a preset with seeded random weights."""
        from services.vla_server.loading import load_for_serving

        m = load_for_serving(preset, checkpoint, device=device, dtype=dtype, seed=seed, **overrides)
        return cls(
            m.model,
            m.tokenizer,
            device=device,
            config=config,
            checkpoint_id=m.checkpoint_id,
            preset=m.preset,
            norm=m.norm,
        )

    # --- lifecycle -------------------------------------------------------------------------

    async def start(self) -> None:
        """Warm up (if configured), then start the batch loop; ``ready`` turns True."""
        if self._loop_task is not None:
            if self._loop_task.get_loop() is not asyncio.get_running_loop():
                raise RuntimeError("this engine already runs on another event loop; use one engine per server")
            return
        if self.config.warmup:
            t0 = time.perf_counter()
            await asyncio.get_running_loop().run_in_executor(self._executor, self._warmup)
            log.info(
                "engine warmed up",
                extra={"warmup_ms": round(1e3 * (time.perf_counter() - t0), 1), "sampling": self.sampler.mode},
            )
        self._queue = asyncio.Queue()
        self._accepting = True
        self._loop_task = asyncio.create_task(self._batch_loop(), name="vla-batch-loop")
        self.ready = True

    async def stop(self) -> None:
        """Refuse new requests, finish the queued ones, stop the loop and the worker."""
        self._accepting = False
        self.ready = False
        if self._loop_task is not None and self._queue is not None:
            await self._queue.put(None)
            await self._loop_task
            self._loop_task = None
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    async def __aenter__(self) -> VlaEngine:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _warmup(self) -> None:
        obs = self.validate(synthetic_observation(0))
        sizes = {1, self.config.max_batch} if self.device.type == "cuda" else {1}
        if self.sampler.graphs_on:
            from services.vla_server.model.sampler import bucket

            sizes = {bucket(n) for n in range(1, self.config.max_batch + 1)}
        for n in sorted(sizes):
            self._sample([obs] * n, [0] * n, self.config.default_num_steps)

    # --- the request path ------------------------------------------------------------------

    def validate(self, obs: Observation) -> Observation:
        """Check what the model needs beyond the typed value's own checks (shapes, dtypes, NaN/Inf).

        Raises:
            ValidationError: naming the field (missing camera, wrong image size, bad prompt).
        """
        for cam in emb.VLA_CAMERAS:
            field_name = f"observation.images[{cam}]"
            img = obs.images.get(cam)
            if img is None:
                raise ValidationError(field_name, f"missing camera; the VLA needs {list(emb.VLA_CAMERAS)}")
            if self.config.resize == "exact" and img.shape != emb.IMAGE_SHAPE:
                raise ValidationError(
                    field_name,
                    f"expected {emb.IMAGE_HEIGHT}x{emb.IMAGE_WIDTH} RGB, got {img.shape[0]}x{img.shape[1]} "
                    "(resize policy 'exact': resize on the client, or serve with --resize pad)",
                )
        prompt = obs.prompt.strip()
        if not prompt:
            raise ValidationError("observation.prompt", "empty prompt")
        if len(prompt) > self.config.max_prompt_chars:
            raise ValidationError(
                "observation.prompt", f"{len(prompt)} characters exceeds the limit of {self.config.max_prompt_chars}"
            )
        return obs

    def _num_steps(self, num_steps: int) -> int:
        if num_steps == 0:
            return self.config.default_num_steps
        if not 0 < num_steps <= self.config.max_num_steps:
            raise ValidationError(
                "num_steps", f"expected 0 (default) or 1..{self.config.max_num_steps}, got {num_steps}"
            )
        return num_steps

    def _pending(
        self,
        obs: Observation,
        seed: int | None,
        num_steps: int,
        deadline: float | None,
        prefix: ChunkPrefix | None = None,
    ) -> Pending:
        obs = self.validate(obs)
        seed = secrets.randbits(63) if seed is None else int(seed)
        if not 0 <= seed < 1 << 64:
            raise ValidationError("seed", f"expected 0..2^64-1, got {seed}")
        if prefix is not None and len(prefix.tail) > self.horizon:
            raise ValidationError("previous_tail", f"{len(prefix.tail)} steps exceed the horizon {self.horizon}")
        return Pending(obs, seed, self._num_steps(num_steps), deadline, time.monotonic(), prefix)

    async def submit(
        self,
        obs: Observation,
        *,
        seed: int | None = None,
        num_steps: int = 0,
        deadline: float | None = None,
        prefix: ChunkPrefix | None = None,
    ) -> InferResult:
        """Queue one request and wait for its chunk and timing.

        Args:
            obs: the observation.
            seed: noise seed (same seed → same chunk); None draws a fresh one.
            num_steps: Euler steps, 0 = default.
            deadline: ``time.monotonic()`` after which the answer is useless; dropped before compute.
            prefix: real-time chunking: the previous chunk's unexecuted tail and the expected delay
                (:mod:`services.vla_server.rtc`); the new chunk starts on it.

        Raises:
            ValidationError: bad input, naming the field.
            TimeoutError: the deadline passed before the request reached the model.
            UnavailableError: the engine is not running or its queue is full.
        """
        item = self._pending(obs, seed, num_steps, deadline, prefix)
        if deadline is not None and deadline <= item.t_enqueue:
            DROPPED.labels("deadline").inc()
            raise TimeoutError("deadline already passed on arrival")
        if not self._accepting or self._queue is None:
            raise UnavailableError("the VLA engine is not serving (starting up or shutting down)")
        if self._queue.qsize() >= self.config.max_queue:
            DROPPED.labels("queue_full").inc()
            raise UnavailableError(f"queue full ({self.config.max_queue} requests waiting); retry another replica")
        item.future = asyncio.get_running_loop().create_future()
        self._queue.put_nowait(item)
        QUEUE_DEPTH.inc()
        return await item.future

    async def infer(
        self,
        obs: Observation,
        *,
        seed: int | None = None,
        num_steps: int = 0,
        deadline: float | None = None,
        prefix: ChunkPrefix | None = None,
    ) -> ActionChunk:
        """The action chunk for ``obs`` (see :meth:`submit`)."""
        return (await self.submit(obs, seed=seed, num_steps=num_steps, deadline=deadline, prefix=prefix)).chunk

    def infer_blocking(
        self, obs: Observation, *, seed: int | None = None, num_steps: int = 0, prefix: ChunkPrefix | None = None
    ) -> ActionChunk:
        """One request alone, bypassing the queue (a batch of one on the engine's worker thread)."""
        item = self._pending(obs, seed, num_steps, None, prefix)
        self._executor.submit(self._compute, [item]).result()
        if item.error is not None:
            raise item.error
        assert item.result is not None
        return item.result.chunk

    # --- batching --------------------------------------------------------------------------

    async def _batch_loop(self) -> None:
        assert self._queue is not None
        batcher = DynamicBatcher(self.config.max_batch, self.config.max_queue_delay_ms / 1e3, self._compute_on_worker)
        await batcher.run(self._queue, on_batch=lambda n: QUEUE_DEPTH.dec(n), on_drop=lambda r: DROPPED.labels(r).inc())

    async def _compute_on_worker(self, items: list[Pending]) -> None:
        await asyncio.get_running_loop().run_in_executor(self._executor, self._compute, items)

    # --- compute (worker thread) -----------------------------------------------------------

    def noise(self, seed: int) -> torch.Tensor:
        """``[H, 64]`` float32 standard normal noise of one request (t = 1 is noise), from its seed alone."""
        gen = torch.Generator(device="cpu").manual_seed(seed)
        return torch.randn(self.horizon, emb.ACTION_DIM, generator=gen, dtype=torch.float32)

    def _sample(
        self,
        obs: Sequence[Observation],
        seeds: Sequence[int],
        num_steps: int,
        prefixes: Sequence[ChunkPrefix | None] = (),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the model on one batch; returns actions ``[B, H, 64]`` float32 and expert counts ``[B, E]``."""
        from services.vla_server.model import ModelInputs

        with torch.inference_mode():
            inputs = ModelInputs.from_observations(list(obs), self.tokenizer, self.model.config, self.device)
            if self.norm is not None:  # the units the model was trained in (the checkpoint's norm_stats)
                inputs = dataclasses.replace(inputs, **{k: self._normalize(k, getattr(inputs, k)) for k in _SENSORS})
            noise = torch.stack([self.noise(s) for s in seeds]).to(self.device)
            rtc: dict[str, torch.Tensor] = {}
            if any(p is not None for p in prefixes):
                tails, weights = batch_prefixes(prefixes, self.horizon, self.norm)
                rtc = {"prefix": torch.from_numpy(tails).to(self.device), "prefix_weight": torch.from_numpy(weights)}
                rtc["prefix_weight"] = rtc["prefix_weight"].to(self.device)
            actions, counts = self.sampler(inputs, noise, num_steps, **rtc)
            actions_np = actions.detach().float().cpu().numpy()
            if self.norm is not None:
                actions_np = self.norm.unnormalize("actions", actions_np)
            counts_np = counts.detach().float().cpu().numpy()
        return actions_np, counts_np

    def _normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        assert self.norm is not None
        mean = torch.as_tensor(self.norm.mean[name], device=x.device)
        std = torch.as_tensor(self.norm.std[name], device=x.device)
        return ((x.float() - mean) / std).to(x.dtype)

    def _compute(self, items: list[Pending]) -> None:
        t0 = time.monotonic()
        actions, counts = self._sample(
            [i.obs for i in items], [i.seed for i in items], items[0].num_steps, [i.prefix for i in items]
        )
        t1 = time.monotonic()
        with self._lock:
            self.model_calls += 1
        MODEL_CALLS.inc()
        BATCH_SIZE.observe(len(items))
        INFER_SECONDS.observe(t1 - t0)
        infer_ms = 1e3 * (t1 - t0)
        for k, item in enumerate(items):
            if not np.isfinite(actions[k]).all():  # this request alone; its batch-mates are unaffected
                item.error = ValidationError(
                    "observation", "the model produced non-finite actions for this input (state/force/tactile scale?)"
                )
                continue
            QUEUE_SECONDS.observe(t0 - item.t_enqueue)
            queue_ms = 1e3 * (t0 - item.t_enqueue)
            total_ms = 1e3 * (t1 - item.t_enqueue)
            chunk = ActionChunk(
                actions=actions[k],
                step=item.obs.step,
                checkpoint_id=self.checkpoint_id,
                server_ms=total_ms,
                expert_counts=counts[k],
            )
            item.result = InferResult(chunk, Timing(queue_ms, infer_ms, total_ms, len(items)))

    # --- metadata --------------------------------------------------------------------------

    def metadata(self) -> VlaMetadata:
        cfg = self.model.config
        return VlaMetadata(
            action_names=emb.ACTION_NAMES,
            state_names=emb.JOINT_NAMES,
            horizon=self.horizon,
            cameras=emb.VLA_CAMERAS,
            image_height=emb.IMAGE_HEIGHT,
            image_width=emb.IMAGE_WIDTH,
            checkpoint_id=self.checkpoint_id,
            preset=self.preset,
            default_num_steps=self.config.default_num_steps,
            max_prompt_tokens=int(getattr(cfg, "max_token_len", 0) or getattr(cfg, "max_prompt_tokens", 0) or 0),
            control_hz=emb.CONTROL_HZ,
            ablations={k: bool(getattr(cfg, k, False)) for k in ("no_force", "no_tactile", "no_copilot")},
        )


_SENSORS = ("state", "force", "tactile")


def _is_identity(norm: NormStats) -> bool:
    return all(not norm.mean[k].any() and (norm.std[k] == 1).all() for k in (*_SENSORS, "actions"))
