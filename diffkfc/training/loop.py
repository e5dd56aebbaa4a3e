"""The training loop: data, text cache, model, Adam + EMA, logging, checkpoints, resume.

Exact resume: every random draw of step ``s`` is seeded from ``(seed, s, rank)``
(:mod:`diffkfc.training.data`), the data order is a pure function of the step, and a
checkpoint holds the weights, the EMA, the optimizer state and the RNG states. So
``N`` steps straight and ``k`` steps + resume + ``N - k`` steps give bitwise-identical
weights on the CPU (on the GPU up to cuBLAS/atomics nondeterminism).

Run directory::

    <out>/train_config.json       the TrainConfig of the latest (re)start
    <out>/log.jsonl               {"step", "loss", <loss terms>, "grad_norm", "lr",
                                   "steps_per_s", "samples_per_s", "epoch", "time"}
    <out>/checkpoints/step-XXXXXXXX/   see diffkfc.model.checkpoint
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io.atomic import atomic_write_text
from ..model.checkpoint import (
    EMA_FILE,
    MODEL_FILE,
    CHECKPOINTS,
    STEP_DIR,
    load_optimizer_state,
    load_train_state,
    load_weights,
    read_config,
    resolve_checkpoint,
    save_checkpoint,
)
from .clipping import clip_gradients
from .config import TrainConfig
from .data import MODEL_STREAM, ShardedBatches, StepBatches, seed_globals, step_generator, step_seed
from .ddp import DistContext, init_distributed, resolve_device
from .ema import EMA
from .losses import (compile_dynamic, compile_loss, compile_options, padded_length_count,
                     raise_recompile_limit)
from .prefetch import prefetch_to_device
from .state import capture_rng, restore_rng, weights_digest
from .text import ensure_text_cache

__all__ = ["train", "Trainer", "TrainStep", "read_terms", "find_latest_checkpoint", "checkpoint_dir", "amp_dtype_for"]

log = logging.getLogger("diffkfc.cli.train")

def checkpoint_dir(out: str | os.PathLike, step: int) -> Path:
    return Path(out) / CHECKPOINTS / f"step-{step:08d}"


def find_latest_checkpoint(path: str | os.PathLike) -> Path:
    """``path`` itself if it is a checkpoint, else the newest ``checkpoints/step-*`` in it."""
    return resolve_checkpoint(path, what="--resume")


def run_dir_of(checkpoint: Path) -> Path:
    """The training run directory a checkpoint belongs to (``RUN/checkpoints/step-*`` → ``RUN``)."""
    checkpoint = Path(checkpoint)
    if checkpoint.parent.name == CHECKPOINTS and STEP_DIR.match(checkpoint.name):
        return checkpoint.parent.parent
    return checkpoint.parent


def amp_dtype_for(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype (``None`` = plain fp32)."""
    if precision == "fp32" or (precision == "auto" and device.type != "cuda"):
        return None
    return torch.bfloat16


@dataclass
class TrainStep:
    """One optimisation step: loss under autocast, backward, clip, Adam, EMA.

    ``model`` is what the loss calls (possibly DDP-wrapped); ``net`` the bare network.
    Shared by :func:`train` and ``benchmarks/bench_train.py``. Returns the loss terms as
    detached 0-d tensors on the device (nothing is read back here: the loop accumulates
    them on the device and reads them every ``log_every`` steps); terms the loss already
    gives as Python floats stay floats. ``step_graphs``: everything from the loss to
    ``Adam.step`` replayed as one CUDA graph per batch shape (:mod:`.graphs`).
    """

    model: torch.nn.Module
    net: torch.nn.Module
    optimizer: torch.optim.Optimizer
    ema: EMA | None
    schedule: Any
    loss_kwargs: dict[str, Any]
    device: torch.device
    amp_dtype: torch.dtype | None = None
    grad_clip: float = 1.0
    cuda_graphs: bool = False  # compiled with CUDA graphs (mode reduce-overhead / max-autotune)
    loss_fn: Any = None  # losses.loss_from_draws, or compile_loss()'s compiled version (None: eager)
    step_graphs: bool = False  # the whole step as one CUDA graph per batch shape (graphs.StepGraphs)
    _graphs: Any = field(default=None, init=False, repr=False, compare=False)

    def __call__(self, batch: Any, text_emb: torch.Tensor,
                 generator: torch.Generator | None) -> dict[str, "torch.Tensor | float"]:
        from .losses import training_draws

        if self.cuda_graphs:  # a new iteration: the graphs may reuse the last step's outputs
            torch.compiler.cudagraph_mark_step_begin()
        self.model.train()
        x0, pad, draws = training_draws(self.model, batch, text_emb, self.schedule, generator=generator,
                                        dropout_sites=self.dropout_sites(), **self.loss_kwargs)
        inputs = (x0, pad, text_emb, draws)
        if self.step_graphs:
            if self._graphs is None:
                from .graphs import StepGraphs

                self._graphs = StepGraphs(self.optimizer)
            out = self._graphs.run(self._update, inputs)
        else:
            out = self._update(*inputs)
        if self.ema is not None:
            self.ema.update(self.net)
        return out

    def dropout_sites(self) -> int:
        """Hash-dropout seeds this step draws: the network's dropout sites where
        :func:`~diffkfc.model.dropout.uses_hash_dropout` holds (by default the compiled step
        on CUDA), else 0 (torch's dropout)."""
        from ..model.dropout import uses_hash_dropout

        sites = int(getattr(self.net, "dropout_sites", 0))
        compiled = self.loss_fn is not None and getattr(self.loss_fn, "_kw", {}).get("backend", "inductor") == "inductor"
        if not sites or not uses_hash_dropout(self.device, compiled):
            return 0
        return sites

    def _update(self, x0: torch.Tensor, pad: torch.Tensor, text_emb: torch.Tensor, draws: Any) -> dict[str, Any]:
        """The loss, backward, clipping and Adam: the part a step graph records."""
        from .losses import loss_from_draws

        kw = {k: self.loss_kwargs[k] for k in ("skeleton", "mean", "std", "weights") if k in self.loss_kwargs}
        loss, terms = (self.loss_fn or loss_from_draws)(self.model, x0, pad, text_emb, draws, self.schedule,
                                                        amp_dtype=self.amp_dtype, **kw)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.net.parameters() if p.grad is not None]
        grad_norm = clip_gradients(params, self.grad_clip, self.optimizer)
        self.optimizer.step()
        # (a CUDA graph's outputs are overwritten by its next replay: the caller gets copies)
        keep = (lambda v: v.detach().float().clone()) if self.cuda_graphs else (lambda v: v.detach().float())
        out: dict[str, Any] = {"loss": keep(loss)}
        out.update({k: (keep(v) if isinstance(v, torch.Tensor) else v) for k, v in terms.items() if k != "loss"})
        out["grad_norm"] = grad_norm.detach().float()
        return out


def read_terms(sums: dict[str, Any], count: int) -> dict[str, float]:
    """Means over ``count`` steps of accumulated terms (device tensors or floats): ONE host
    read for all of them."""
    keys = sorted(sums)
    tensors = [k for k in keys if isinstance(sums[k], torch.Tensor)]
    values = dict(zip(tensors, torch.stack([sums[k].float() for k in tensors]).tolist())) if tensors else {}
    return {k: float(values.get(k, sums[k])) / count for k in keys}


def _batch_to(batch: Any, device: torch.device) -> Any:
    if hasattr(batch, "to"):
        return batch.to(device, non_blocking=True)
    import dataclasses

    return dataclasses.replace(
        batch, **{f.name: getattr(batch, f.name).to(device, non_blocking=True)
                  for f in dataclasses.fields(batch) if isinstance(getattr(batch, f.name), torch.Tensor)}
    )


def _prepare_data(cfg: TrainConfig, ctx: DistContext) -> Path:
    if cfg.data is not None:
        root = Path(cfg.data)
        if not root.is_dir():
            raise ValueError(f"--data {root}: not a directory")
        return root
    from ..data import ensure_deepmimic

    if ctx.is_main:
        root = ensure_deepmimic()
    ctx.barrier()
    if not ctx.is_main:
        root = ensure_deepmimic()
    return Path(root)


def _model_config(cfg: TrainConfig, dataset: Any, text_encoder: str | None):
    from ..model.config import model_config

    overrides = dict(cfg.model_overrides)
    overrides.setdefault("feature_dim", int(dataset.feature_dim))
    if text_encoder is not None:
        overrides.setdefault("text_encoder", text_encoder)
    return model_config(cfg.preset, **overrides)


def _check_same_model(ckpt_model: dict[str, Any], built: dict[str, Any], where: Path) -> None:
    diff = {k: (ckpt_model.get(k), built.get(k)) for k in set(ckpt_model) | set(built) if ckpt_model.get(k) != built.get(k)}
    if diff:
        detail = ", ".join(f"{k}: checkpoint {a!r} vs run {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ValueError(f"--resume {where}: the checkpoint's model differs from this run's ({detail})")


def _trim_log(path: Path, step: int) -> None:
    """Drop log lines past ``step`` (a run that went on after its last checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))


def _prune(out: Path, keep_last: int) -> None:
    if keep_last <= 0:
        return
    dirs = sorted(d for d in (out / CHECKPOINTS).iterdir() if STEP_DIR.match(d.name))
    for d in dirs[:-keep_last]:
        shutil.rmtree(d, ignore_errors=True)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, disable=not enabled,
                smoothing=0.1)


def train(cfg: TrainConfig) -> Path:
    """Train DiffKFC as ``cfg`` says; returns the final checkpoint directory.

    Under ``torchrun`` every process runs this; rank 0 writes logs and checkpoints.
    """
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"train: cfg must be a TrainConfig, got {type(cfg).__name__}")
    cfg = cfg.resolved()
    check_run_dir(cfg)
    ctx = init_distributed(cfg.device)
    try:
        return Trainer(cfg, ctx).run()
    finally:
        ctx.close()


def check_run_dir(cfg: TrainConfig) -> None:
    """A run is never overwritten by accident: an existing non-empty ``cfg.out`` needs
    ``resume`` (continue it) or ``overwrite`` (start it anew: its checkpoints and log are
    deleted, nothing else)."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    if cfg.resume is not None or not out.is_dir() or not any(out.iterdir()):
        return
    if not cfg.overwrite:
        raise ValueError(f"--out {out} already holds a run; continue it with --resume {out}, "
                         f"or start it anew with --overwrite (deletes its checkpoints and log.jsonl)")
    if int(os.environ.get("RANK", "0")) == 0:
        shutil.rmtree(out / CHECKPOINTS, ignore_errors=True)
        for name in ("log.jsonl", "train_config.json"):
            (out / name).unlink(missing_ok=True)


class Trainer:
    """A set-up training run: ``Trainer(cfg, ctx).run()`` trains and returns the last checkpoint.

    Attributes after construction: ``net`` (the bare ``DiffKFC``), ``model`` (DDP-wrapped
    under ``torchrun``), ``optimizer``, ``ema``, ``dataset``, ``cache`` (text), ``step``.
    """

    def __init__(self, cfg: TrainConfig, ctx: DistContext | None = None) -> None:
        from ..data import MotionDataset, collate_motions
        from ..diffusion import NoiseSchedule
        from .losses import LossWeights
        from ..model import DiffKFC

        cfg = self.cfg = cfg.resolved()
        self.ctx = ctx = ctx or DistContext(device=resolve_device(cfg.device))
        device = self.device = ctx.device
        if cfg.step_graphs:  # before any data or model work: a clear error naming the setting
            from .graphs import check_step_graphs

            check_step_graphs(device, distributed=ctx.distributed, compile_mode=cfg.compile_mode)
            if not cfg.length_bucket:
                log.warning("--step-graphs without --length-bucket: every padded length is a graph of its own "
                            "(16 at most, the rest eager); --length-bucket 32 keeps them few")
        if cfg.compile_workers and ctx.distributed:
            raise ValueError("--compile-workers compiles ahead for one process; under torchrun each rank compiles "
                             "its own graphs (leave --compile-workers at 0)")
        self.out = Path(cfg.out)
        resume_dir = self.resume_dir = find_latest_checkpoint(cfg.resume) if cfg.resume else None
        resume_cfg = read_config(resume_dir) if resume_dir is not None else None

        # ---- data + text cache
        root = self.root = _prepare_data(cfg, ctx)
        dataset = self.dataset = MotionDataset(root, cfg.split, **cfg.dataset_options())
        text_name = cfg.text_encoder
        if text_name is None and resume_cfg is not None:
            text_name = resume_cfg["model"].get("text_encoder")
        model_cfg = self.model_config = _model_config(cfg, dataset, text_name)
        self.cache = ensure_text_cache(root, model_cfg.text_encoder, dataset.all_captions(), ctx=ctx,
                                       encoder_path=cfg.text_encoder_path, dim=model_cfg.text_dim)

        # ---- model, optimizer, EMA
        torch.manual_seed(cfg.seed)
        net = self.net = DiffKFC(model_cfg).to(device)
        optimizer = self.optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=device.type == "cuda")
        ema = self.ema = EMA(net, decay=cfg.ema_decay, warmup=cfg.ema_warmup, every=cfg.ema_every)
        self.step = 0
        if resume_dir is not None:
            _check_same_model(resume_cfg["model"], model_cfg.to_dict(), resume_dir)
            net.load_state_dict(load_weights(resume_dir / MODEL_FILE, net.state_dict()))
            state = load_train_state(resume_dir)
            ema_file = resume_dir / EMA_FILE
            ema_state = load_weights(ema_file, net.state_dict()) if ema_file.is_file() else net.state_dict()
            ema.load_state_dict(ema_state, num_updates=int(state.get("ema_updates", resume_cfg["step"])),
                                num_steps=int(resume_cfg["step"]))
            optimizer.load_state_dict(load_optimizer_state(resume_dir))
            for group in optimizer.param_groups:  # the run's lr wins over the checkpoint's
                group["lr"] = cfg.lr
            restore_rng(state["rng"])
            self.step = int(resume_cfg["step"])
            if ctx.is_main:
                log.info("resuming from %s at step %d", resume_dir, self.step)

        self.model: torch.nn.Module = net
        if ctx.distributed:
            self.model = torch.nn.parallel.DistributedDataParallel(
                net, device_ids=[device.index] if device.type == "cuda" else None, broadcast_buffers=False
            )
        loss_fn = None
        if cfg.compile:
            kw = compile_options(cfg.compile, cfg.compile_mode)
            # with length buckets a few static shapes; without, dynamic shapes (the global DMA
            # window still specialises on N: past dynamo's recompile limit it runs eagerly);
            # compile_shapes="static": a graph per padded length, all of them kept
            dynamic = compile_dynamic(cfg.compile_shapes, cfg.length_bucket)
            if cfg.compile_shapes == "static":
                raise_recompile_limit(padded_length_count(dataset.max_length, cfg.length_bucket,
                                                          DiffKFC.CONDITION_TOKENS) + 4)
            if ctx.distributed:  # the DDP module compiled, after DDP as torch recommends
                self.model = torch.compile(self.model, backend=cfg.compile, dynamic=dynamic, **kw)
            else:  # the whole loss: network, forward process and kinematic losses in one graph
                loss_fn = compile_loss(cfg.compile, cfg.compile_mode, dynamic)
        schedule = NoiseSchedule().to(device)
        mean = torch.as_tensor(dataset.mean, dtype=torch.float32, device=device)
        std = torch.as_tensor(dataset.std, dtype=torch.float32, device=device)
        self.step_fn = TrainStep(
            model=self.model, net=net, optimizer=optimizer, ema=ema, schedule=schedule, device=device,
            amp_dtype=amp_dtype_for(cfg.precision, device), grad_clip=cfg.grad_clip,
            cuda_graphs=bool(cfg.compile) and cfg.compile_mode in ("reduce-overhead", "max-autotune"),
            loss_fn=loss_fn, step_graphs=cfg.step_graphs,
            loss_kwargs=dict(skeleton=dataset.skeleton, mean=mean, std=std, weights=LossWeights(**cfg.loss_weights),
                             keyframe_rate=cfg.keyframe_rate, keyframe_drop=cfg.keyframe_drop,
                             placement_drop=cfg.placement_drop,
                             text_drop=cfg.text_drop),
        )
        lengths = None
        if cfg.group_by_length:
            if getattr(dataset, "random_crop", False) and getattr(dataset, "crop", None) == "uniform":
                raise ValueError("group_by_length: the data set crops motions to random lengths (augment='clips'), "
                                 "so batches cannot be grouped by length; use augment='none' (--augment none)")
            if not hasattr(dataset, "nominal_lengths"):
                raise ValueError(f"group_by_length: {type(dataset).__name__} has no nominal_lengths()")
            lengths = dataset.nominal_lengths()
        self.batches = ShardedBatches(len(dataset), batch_size=cfg.batch_size, world_size=ctx.world_size,
                                      rank=ctx.rank, seed=cfg.seed, lengths=lengths, group=cfg.group_by_length)
        self._collate = (functools.partial(collate_motions, pad_multiple=cfg.length_bucket,
                                           max_frames=getattr(dataset, "max_length", None),
                                           pad_offset=DiffKFC.CONDITION_TOKENS)
                         if cfg.length_bucket else collate_motions)
        self.extra_config = {
            "preset": cfg.preset,
            "mean": [float(v) for v in np.asarray(dataset.mean, dtype=np.float32).reshape(-1)],
            "std": [float(v) for v in np.asarray(dataset.std, dtype=np.float32).reshape(-1)],
            "skeleton": dataset.skeleton.name,
            "text_encoder": model_cfg.text_encoder,
            "text_dim": model_cfg.text_dim,
            "feature_dim": model_cfg.feature_dim,
            "max_length": int(dataset.max_length),  # the longest motion trained on: sampling's limit
            "dataset": str(root),
            "text_cache": str(self.cache.path) if self.cache.path is not None else None,
            "train": cfg.to_dict(),
            "world_size": ctx.world_size,
        }

    # ------------------------------------------------------------------ checkpoints
    def save(self, step: int) -> Path:
        target = checkpoint_dir(self.out, step)
        if self.ctx.is_main:
            state = {"step": step, "rng": capture_rng(), "sampler": self.batches.state_dict(step),
                     "ema_updates": self.ema.num_updates, "world_size": self.ctx.world_size}
            save_checkpoint(target, self.net, ema=self.ema.state_dict(), optimizer=self.optimizer,
                            extra_config=self.extra_config, step=step, rng=state)
            _prune(self.out, self.cfg.keep_last)
        self.ctx.barrier()
        return target

    def check_in_sync(self) -> str:
        """sha256 of the weights; under DDP, raise if the ranks' weights differ."""
        digest = weights_digest(self.net)
        if self.ctx.distributed:
            import torch.distributed as dist

            digests: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(digests, digest)
            if len(set(digests)) != 1:
                raise RuntimeError(f"DDP ranks hold different weights at step {self.step}: {digests}")
        return digest

    def precompile(self) -> dict[str, Any] | None:
        """With ``compile_workers`` (given, or :func:`.precompile.auto_workers`), that many
        processes compile this run's static graphs side by side (:func:`.precompile.precompile`);
        the run's steps then load them from Inductor's cache. ``None`` when none ran."""
        from ..model import DiffKFC
        from .precompile import auto_workers, padded_lengths, precompile

        cfg = self.cfg
        if cfg.compile_workers == 0 or cfg.compile_shapes != "static":
            return None
        lengths = padded_lengths(self.dataset, cfg.length_bucket, DiffKFC.CONDITION_TOKENS)
        workers = cfg.compile_workers
        if workers is None:
            workers = auto_workers(cfg.compile, len(lengths), distributed=self.ctx.distributed)
        if not workers:
            return None
        log.info("compiling padded lengths %s with %d workers", lengths, min(workers, len(lengths)))
        self.precompiled = precompile(cfg, lengths, workers, show_progress=self.ctx.is_main and sys.stderr.isatty())
        return self.precompiled

    # ------------------------------------------------------------------ loop
    def run(self) -> Path:
        cfg, ctx, device = self.cfg, self.ctx, self.device
        out, log_path = self.out, self.out / "log.jsonl"
        if ctx.is_main:
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out / "train_config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
            if self.resume_dir is not None:
                _trim_log(log_path, self.step)
        ctx.barrier()
        loader = torch.utils.data.DataLoader(
            StepBatches(self.dataset, self.batches, self._collate, start=self.step, stop=cfg.max_steps),
            batch_size=None, shuffle=False, num_workers=cfg.num_workers, pin_memory=device.type == "cuda",
        )
        show = ctx.is_main and sys.stderr.isatty()
        if self.step < cfg.max_steps:
            self.precompile()
        bar = _progress(cfg.max_steps, self.step, show)
        sums: dict[str, float] = {}
        count = 0
        t_last = time.perf_counter()
        last_saved = self.resume_dir if self.step >= cfg.max_steps else None

        def to_device(item):  # one step ahead, its copies on a side stream (prefetch_to_device)
            step, batch = item
            batch = _batch_to(batch, device)
            text_emb = self.cache.encode(list(batch.texts))
            if device.type == "cuda":  # pinned: an asynchronous copy (from pageable memory it would sync)
                text_emb = text_emb.pin_memory()
            return step, batch, text_emb.to(device, non_blocking=True)

        try:
            for step, batch, text_emb in prefetch_to_device(loader, to_device, device):
                seed = step_seed(cfg.seed, step, ctx.rank, MODEL_STREAM)
                seed_globals(seed)
                generator = step_generator(seed, device)
                terms = self.step_fn(batch, text_emb, generator)  # device tensors: no host read per step
                self.step = done = step + 1
                for k, v in terms.items():
                    sums[k] = sums[k] + v if k in sums else v
                count += 1
                bar.update(1)
                if done % cfg.log_every == 0 or done == cfg.max_steps:
                    keys = sorted(sums)
                    local = read_terms(sums, count)
                    if not math.isfinite(local["loss"]):
                        raise FloatingPointError(f"training loss is {local['loss']} over steps {done - count + 1}..{done} "
                                                 f"(rank {ctx.rank})")
                    if show:
                        bar.set_postfix(loss=f"{local['loss']:.4f}", refresh=False)
                    means = ctx.all_reduce_mean([local[k] for k in keys])
                    sps = count / max(time.perf_counter() - t_last, 1e-9)
                    if ctx.is_main:
                        record: dict[str, Any] = {"step": done, "loss": None}
                        record.update(zip(keys, means))
                        record.update({"lr": self.optimizer.param_groups[0]["lr"], "steps_per_s": sps,
                                       "samples_per_s": sps * self.batches.global_batch,
                                       "epoch": self.batches.position(done)[0], "time": time.time()})
                        with open(log_path, "a", encoding="utf-8") as f:
                            f.write(json.dumps(record) + "\n")
                    sums, count, t_last = {}, 0, time.perf_counter()
                if done % cfg.save_every == 0 or done == cfg.max_steps:
                    last_saved = self.save(done)
                    t_last = time.perf_counter()  # checkpoint time is not training time
        finally:
            bar.close()
        if last_saved is None:
            last_saved = self.save(self.step)
        self.check_in_sync()
        ctx.barrier()
        return last_saved
