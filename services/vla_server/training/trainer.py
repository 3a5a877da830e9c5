"""The training loop: one process or many under torchrun (DDP), resumable to the step.

Per step: this rank's indices (``DistributedSampler``, epoch-seeded) → samples → collate (per-sample ε, t,
jitter) → the global loss weight (all-reduce) → forward/backward under DDP (bf16 autocast on CUDA) → clip,
AdamW, schedule → log, validate, checkpoint on rank 0.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import asdict
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler

from services.vla_server.training import records
from services.vla_server.training.recipe import VAL_STEP, Augment, Batch, FlowLoss, Schedule, collate
from services.vla_server.training.setup import TrainArgs, build_model, datasets, init_distributed, model_config


class Trainer:
    """One run of ``dexmode train vla``; :meth:`run` returns the summary ``--json`` prints."""

    def __init__(self, args: TrainArgs) -> None:
        from services.vla_server.loading import tokenizer_path
        from services.vla_server.model.tokenizer import make_tokenizer

        torch.set_num_threads(args.threads)
        self.args, self.dist = args, init_distributed(args.device)
        self.cfg = model_config(args)
        self.tokenizer_file = tokenizer_path(str(args.init_from)) if args.init_from else None
        self.source, self.train_ds, self.val_ds = datasets(
            args, self.cfg, make_tokenizer(self.cfg, self.tokenizer_file)
        )
        self.global_batch = args.batch_size * self.dist.world
        self.sampler = DistributedSampler(
            range(len(self.train_ds)), self.dist.world, self.dist.rank, shuffle=True, seed=args.seed
        )  # type: ignore[arg-type]
        self.steps_per_epoch = len(self.sampler) // args.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(f"{len(self.train_ds)} training samples: fewer than the global batch {self.global_batch}")
        torch.manual_seed(args.seed)  # the same initial weights on every rank
        model, self.parent = build_model(self.cfg, args.init_from)
        self.model = model.to(self.dist.device).train()
        self.loss = FlowLoss(self.model, self._all_mean_detached)
        ddp = torch.nn.parallel.DistributedDataParallel
        self.net = ddp(self.loss) if self.dist.world > 1 else self.loss
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=args.lr, betas=(0.9, 0.95), eps=1e-8, weight_decay=args.weight_decay
        )
        self.schedule = Schedule(args.lr, args.warmup_steps, args.steps, args.min_lr_ratio)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self.schedule.factor)
        self.step, self.resumed_from = 0, None
        torch.manual_seed(args.seed + 1000 * (self.dist.rank + 1))  # router jitter: its own stream per rank
        if args.resume:
            self._resume()
        self.fingerprint = records.dataset_fingerprint(args.dataset)
        # --state-noise is in the state's units (rad): per normalised dim, divided by that dim's std
        noise = args.state_noise / self.train_ds.norm.std["state"] if args.state_noise > 0 else 0.0
        self.augment = Augment(args.color_jitter, args.random_shift, noise)
        self._epoch_indices: tuple[int, list[int]] = (-1, [])

    # --- data ------------------------------------------------------------------------------------

    def batch(self, step: int) -> Batch:
        """This rank's batch of optimizer step ``step`` (0-based), a pure function of (seed, step, rank)."""
        epoch, k = divmod(step, self.steps_per_epoch)
        if self._epoch_indices[0] != epoch:
            self.sampler.set_epoch(epoch)
            self._epoch_indices = (epoch, list(self.sampler))
        b = self.args.batch_size
        idx = self._epoch_indices[1][k * b : (k + 1) * b]
        samples = [self.train_ds[i] for i in idx]
        return collate(samples, self.cfg, self.args.seed, step, self.augment).to(self.dist.device)

    def _autocast(self) -> contextlib.AbstractContextManager:
        bf16 = self.args.precision == "bf16" or (self.args.precision == "auto" and self.dist.device.type == "cuda")
        return torch.autocast(self.dist.device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    def _all_mean_detached(self, x: torch.Tensor) -> torch.Tensor:
        return self._all_mean(x.detach().clone())

    def _all_mean(self, x: torch.Tensor) -> torch.Tensor:
        if self.dist.world > 1:
            dist.all_reduce(x)
            x = x / self.dist.world
        return x

    # --- one step --------------------------------------------------------------------------------

    def train_step(self) -> dict[str, float]:
        batch = self.batch(self.step)
        weight = self._all_mean(self.loss.weight_sum(batch).detach().clone())  # global weight / world
        with self._autocast():
            loss, metrics = self.net(batch, weight)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.args.grad_clip)
        lr = self.opt.param_groups[0]["lr"]
        self.opt.step()
        self.sched.step()
        self.step += 1
        logged = self._all_mean(torch.stack([metrics["loss"].float(), metrics["fm_loss"].float()]))
        return {"loss": float(logged[0]), "fm_loss": float(logged[1]), "lr": lr}

    @torch.no_grad()
    def validate(self) -> float | None:
        """Masked flow-matching loss on the held-out episodes, fixed ε and t, eval mode (rank 0 only)."""
        if self.val_ds is None:
            return None
        self.model.eval()
        n = len(self.val_ds)
        pick = sorted(
            {round(i * (n - 1) / max(1, self.args.val_samples - 1)) for i in range(min(n, self.args.val_samples))}
        )
        err = weight = 0.0
        for start in range(0, len(pick), self.args.batch_size):
            samples = [self.val_ds[i] for i in pick[start : start + self.args.batch_size]]
            batch = collate(samples, self.cfg, self.args.seed, VAL_STEP, Augment.none()).to(self.dist.device)
            w = self.loss.weight_sum(batch)
            with self._autocast():
                _, m = self.loss(batch, w)
            err, weight = err + float(m["fm_loss"]) * float(w), weight + float(w)
        self.model.train()
        return err / max(weight, 1.0)

    # --- checkpoints -----------------------------------------------------------------------------

    def save(self, val_loss: float | None) -> Any:
        rng = [torch.get_rng_state()] + (
            [torch.cuda.get_rng_state(self.dist.device)] if self.dist.device.type == "cuda" else []
        )
        states: list[Any] = [rng]
        if self.dist.world > 1:
            states = [None] * self.dist.world
            dist.all_gather_object(states, rng)
        if not self.dist.main:
            return None
        trainer_state = {
            "step": self.step, "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict() | {"lr_lambdas": [None]},  # the schedule is code, not state
            "rng": states, "world": self.dist.world, "fingerprint": self.fingerprint,
        }  # fmt: skip
        return records.save(
            self.args.out,
            self.step,
            self.model,
            self._extra(val_loss),
            trainer_state,
            self.args.keep,
            self.tokenizer_file,
        )

    def _extra(self, val_loss: float | None) -> dict[str, Any]:
        return {
            "norm_stats": self.train_ds.norm.to_json(),
            "dataset": {"path": str(self.args.dataset), "fingerprint": self.fingerprint, "key_map": self.args.key_map},
            "lineage": {"command": self.args.command, "parent": self.parent or None, "resumed_from": self.resumed_from},
            "training": {
                "step": self.step, "ablation": self.args.ablation, "preset": self.args.preset, "seed": self.args.seed,
                "world_size": self.dist.world, "global_batch": self.global_batch, "val_loss": val_loss,
            },
        }  # fmt: skip

    def _resume(self) -> None:
        from safetensors.torch import load_file

        from services.vla_server.model.checkpoint import WEIGHTS

        path = records.latest_checkpoint(self.args.out)
        if path is None:
            return  # nothing saved yet: a fresh start
        state = torch.load(path / records.TRAINER_STATE, weights_only=False)
        self.model.load_state_dict(load_file(str(path / WEIGHTS), device=str(self.dist.device)))
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.step, self.resumed_from = int(state["step"]), str(path)
        if state["world"] == self.dist.world:
            rng = state["rng"][self.dist.rank]
            torch.set_rng_state(rng[0])
            if len(rng) > 1 and self.dist.device.type == "cuda":
                torch.cuda.set_rng_state(rng[1], self.dist.device)

    # --- the run ---------------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Train to ``args.steps``; rank 0 shows the bar and writes train.csv, checkpoints and record.json."""
        from tqdm import tqdm

        a, main = self.args, self.dist.main
        if main:
            a.out.mkdir(parents=True, exist_ok=True)
        log = records.CsvLog(a.out / "train.csv", self.step if a.resume else None) if main else None
        show = main and a.progress
        bar = tqdm(total=a.steps, initial=self.step, desc=f"train {a.preset}", unit="step", disable=not show)
        meter = _Rate(self.step, self.global_batch)
        last: dict[str, float] = {"loss": math.nan}
        val_loss, ckpt, end = None, None, min(a.steps, a.stop_at or a.steps)
        while self.step < end:
            last = self.train_step()
            rate, done = meter.update(self.step), self.step == end
            val = self.validate() if main and (self.step % (a.val_every or a.save_every) == 0 or done) else None
            val_loss = val if val is not None else val_loss
            if log is not None and (self.step % a.log_every == 0 or done or val is not None):
                log.row(self.step, last["loss"], val, last["lr"], rate)
            if self.step % a.save_every == 0 or done:
                ckpt = self.save(val_loss)
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.4f}", lr=f"{last['lr']:.2e}", sps=f"{rate:.1f}")
        bar.close()
        if log is not None:
            log.close()
        summary = {"steps": self.step, "final_loss": last["loss"], "val_loss": val_loss,
                   "checkpoint": str(ckpt) if ckpt else None, "samples_per_s": meter.rate}  # fmt: skip
        if main:
            records.write_record(a.out, self._record(summary))
        return summary

    def _record(self, summary: dict[str, Any]) -> dict[str, Any]:
        return {
            "command": self.args.command,
            "args": asdict(self.args),
            "dataset_fingerprint": self.fingerprint,
            "parent": self.parent or None,
            "resumed_from": self.resumed_from,
            "world_size": self.dist.world,
            "result": summary,
        }

    def close(self) -> None:
        if self.dist.world > 1 and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()


class _Rate:
    """Samples/s of this run, counted from after its first step (which decodes videos and warms up)."""

    def __init__(self, step: int, global_batch: int) -> None:
        self.step0, self.batch, self.t0, self.rate = step, global_batch, time.perf_counter(), 0.0

    def update(self, step: int) -> float:
        now = time.perf_counter()
        if step == self.step0 + 1:
            self.rate, self.t0 = self.batch / max(now - self.t0, 1e-9), now
        else:
            self.rate = (step - self.step0 - 1) * self.batch / max(now - self.t0, 1e-9)
        return self.rate
