"""Benchmark training throughput: steps/s, samples/s and peak memory of one preset.

Runs the exact step of ``diffkfc train`` (:class:`diffkfc.training.loop.TrainStep`:
loss under autocast, backward, grad clipping, Adam, EMA) on synthetic HumanML3D-size
batches (t2m skeleton, 263 features, lengths 40..196 padded to the longest; hash text
embeddings) or on a real data set directory (``--data``). Checks first that one step
gives a finite loss and changes the weights, warms up (its last pass over the batches
through the timed path), then times ``--steps`` steps (CUDA-synchronised; each step's time
is also read on the GPU's clock, events on the compute stream, and its median and maximum
printed: one slow step shows as such). Peak memory is ``torch.cuda.max_memory_allocated`` over the timed
steps on GPU (the process's peak RSS on CPU).

Two paths in the same run (``--paths``): ``fast`` (automatic backends, ``--precision``,
optionally ``--compile``) and ``reference`` (``ops.backend("reference")``: pure PyTorch,
fp32, eager), with their ratio. The model's FLOPs per step (forward + backward) are counted
with ``torch.utils.flop_counter`` on every prepared batch during the warm-up; the card's
matmul rate is measured in the run (``bench_sample.matmul_rate``: bf16 8192² on CUDA), and
each row reports the achieved fraction. Random (untrained) weights.

Several runs may share one GPU (``--take-turns FOLDER --parties N``,
:mod:`timing_turns`): they compile and warm up side by side, then each measures the matmul
rate and times its steps while the others wait.

    python benchmarks/bench_train.py --preset small --batch-size 64
    python benchmarks/bench_train.py --preset paper --batch-size 64 --json paper.json
    python benchmarks/bench_train.py --preset tiny --batch-size 8 --steps 5 --device cpu
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from diffkfc import ops
from diffkfc.data import MotionBatch, bucket_length, get_skeleton
from diffkfc.diffusion import NoiseSchedule
from diffkfc.training.losses import LossWeights, compile_dynamic, compile_loss
from diffkfc.model import DiffKFC, HashEncoder, model_config
from diffkfc.training.data import ShardedBatches, StepBatches, step_generator, step_seed
from diffkfc.training.config import TrainConfig
from diffkfc.training.ema import EMA
from diffkfc.training.prefetch import prefetch_to_device
from diffkfc.training.loop import TrainStep, amp_dtype_for


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def _group_picks(group: int, take: int) -> list[int]:
    """Which of a run of ``group`` length-sorted batches to time: ``take`` evenly spaced ones
    (all when ``take`` is 0 or more), so the timed batches span the run's lengths."""
    if take <= 0 or take >= group:
        return list(range(group))
    return sorted({round(j * (group - 1) / (take - 1)) for j in range(take)}) if take > 1 else [group // 2]


def synthetic_batches(batch: int, feature_dim: int, text_dim: int, *, min_len: int, max_len: int, seed: int = 0,
                      bucket: int = 0, group: int = 0, take: int = 0, offset: int = 0):
    """An endless stream of ``(MotionBatch, text_emb)`` with random lengths (CPU tensors),
    padded to the longest (``bucket``: so that it plus ``offset`` is a multiple of it, at most
    ``max_len``, as ``diffkfc train --length-bucket``; the random draws do not depend on it). ``group``: lengths drawn ``group`` batches at a time,
    sorted (longest first) and cut into ``group`` batches, as ``diffkfc train
    --group-by-length``; of each such run ``take`` evenly spaced batches are yielded."""
    g = torch.Generator().manual_seed(seed)
    enc = HashEncoder(dim=text_dim)
    captions = [f"a person does motion number {i}" for i in range(256)]

    def lengths_stream():
        while True:
            if not group:
                yield torch.randint(min_len, max_len + 1, (batch,), generator=g)
                continue
            pool = torch.randint(min_len, max_len + 1, (group * batch,), generator=g).sort(descending=True).values
            for j in _group_picks(group, take):
                yield pool[j * batch:(j + 1) * batch][torch.randperm(batch, generator=g)]

    for lengths in lengths_stream():
        n = int(lengths.max())
        if bucket:
            n = bucket_length(n, bucket, offset, max_len)
        mask = torch.arange(n)[None] < lengths[:, None]
        feats = torch.randn(batch, max_len, feature_dim, generator=g)[:, :n] * mask[..., None]
        texts = [captions[int(i)] for i in torch.randint(len(captions), (batch,), generator=g)]
        yield MotionBatch(feats, lengths, mask, texts, [""] * batch), enc.encode(texts)


def dataset_batches(root: str, batch: int, text_dim: int, seed: int = 0, bucket: int = 0, group: int = 0,
                    take: int = 0, offset: int = 0):
    from diffkfc.data import MotionDataset, collate_motions
    from diffkfc.training.text import ensure_text_cache

    ds = MotionDataset(root, "train")
    cache = ensure_text_cache(root, "hash", ds.all_captions(), dim=text_dim)
    batches = ShardedBatches(len(ds), batch_size=batch, seed=seed, group=group,
                             lengths=ds.nominal_lengths() if group else None)
    collate = (functools.partial(collate_motions, pad_multiple=bucket, max_frames=ds.max_length, pad_offset=offset)
               if bucket
               else collate_motions)
    steps = StepBatches(ds, batches, collate, start=0, stop=10**9)
    picks = _group_picks(group, take) if group else [0]
    period = group if group else 1
    i = 0
    while True:
        for j in picks:
            _, b = steps[i * period + j]
            yield b, cache.encode(list(b.texts))
        i += 1
    # (never returns)


def run(args, path: str = "fast") -> dict:
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if path == "reference":
        ctx = ops.backend("reference")
    else:
        ctx = ops.backend(args.backend) if args.backend else contextlib.nullcontext()
    with ctx:
        return _run(args, path, device)


def _run(args, path: str, device: torch.device) -> dict:
    if args.data:
        from diffkfc.data import MotionDataset

        ds = MotionDataset(args.data, "train")
        skeleton, mean, std = ds.skeleton, ds.mean, ds.std
    else:
        skeleton = get_skeleton(args.skeleton)
        mean, std = np.zeros(skeleton.feature_size, np.float32), np.ones(skeleton.feature_size, np.float32)
    cfg = model_config(args.preset, feature_dim=skeleton.feature_size, text_encoder="hash")
    torch.manual_seed(0)
    net = DiffKFC(cfg).to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4, fused=device.type == "cuda")
    ema = EMA(net, decay=TrainConfig.ema_decay, every=args.ema_every)
    amp = amp_dtype_for("fp32" if path == "reference" else args.precision, device)
    model, loss_fn = net, None
    if path == "fast" and args.compile:
        # as diffkfc train --compile: with length buckets automatic (the first length static, a dynamic
        # graph from the second on), without them dynamic; --shapes static compiles each padded length alone
        dynamic = compile_dynamic(args.shapes, args.length_bucket)
        if args.compile_scope == "model":  # the network only (diffkfc train under DDP)
            model = torch.compile(net, dynamic=dynamic, **({"mode": args.compile_mode} if args.compile_mode else {}))
        else:  # the whole loss (diffkfc train --compile on one process)
            loss_fn = compile_loss("inductor", args.compile_mode, dynamic, inductor_options(args.inductor_options))
    step = TrainStep(
        model=model, net=net, optimizer=optimizer, ema=ema, schedule=NoiseSchedule().to(device), device=device,
        amp_dtype=amp, grad_clip=1.0,
        cuda_graphs=path == "fast" and args.compile and args.compile_mode in ("reduce-overhead", "max-autotune"),
        loss_fn=loss_fn, step_graphs=path == "fast" and args.step_graphs,
        loss_kwargs=dict(skeleton=skeleton, mean=torch.as_tensor(mean, device=device),
                         std=torch.as_tensor(std, device=device),
                         weights=LossWeights.simple_only() if args.loss == "simple" else LossWeights()),
    )
    n_prepared = min(args.steps, 16)
    if args.data:
        stream = dataset_batches(args.data, args.batch_size, cfg.text_dim, bucket=args.length_bucket,
                                 group=args.group_by_length, take=n_prepared, offset=args.pad_offset)
    else:
        stream = synthetic_batches(args.batch_size, cfg.feature_dim, cfg.text_dim, min_len=args.min_frames,
                                   max_len=args.max_frames, bucket=args.length_bucket, group=args.group_by_length,
                                   take=n_prepared, offset=args.pad_offset)
    prepared = [next(stream) for _ in range(n_prepared)]  # data time is not measured
    if device.type == "cuda":  # as diffkfc train's DataLoader(pin_memory=True): asynchronous copies
        prepared = [(b.pin_memory(), emb.pin_memory()) for b, emb in prepared]

    def one(i: int) -> dict:  # eager first steps and the FLOP count: copies on the compute stream
        b, emb = prepared[i % len(prepared)]
        g = step_generator(step_seed(0, i, 0, 1), device)
        return step(b.to(device, non_blocking=True), emb.to(device, non_blocking=True), g)

    def steps(start: int, count: int, marks: list | None = None):
        """Steps ``start ..`` as ``diffkfc train`` runs them: each batch copied to the device on a
        side stream while the step before runs (:func:`diffkfc.training.prefetch.prefetch_to_device`).
        ``marks`` collects a :class:`StepClock` mark before each step and one after the last."""
        def move(i):
            b, emb = prepared[i % len(prepared)]
            return i, b.to(device, non_blocking=True), emb.to(device, non_blocking=True)

        out = None
        for i, b, emb in prefetch_to_device(range(start, start + count), move, device):
            if marks is not None:
                marks.append(StepClock.mark(device))
            out = step(b, emb, step_generator(step_seed(0, i, 0, 1), device))
        if marks is not None:
            marks.append(StepClock.mark(device))
        return out

    if args.warm_cache is not None:  # fill the compile cache for a share of the lengths, then stop
        return _warm_cache(args, prepared, one)
    # correctness first: a finite loss and weights that move
    before = [p.detach().clone() for p in net.parameters()]
    terms = one(0)
    moved = any(not torch.equal(a, p.detach()) for a, p in zip(before, net.parameters()))
    if not (np.isfinite(float(terms["loss"])) and moved):
        raise RuntimeError(f"bench_train: the first step is broken (terms {terms}, weights moved: {moved})")
    del before
    # FLOPs of every prepared batch, counted on the bare (eager) network: a compiled model
    # must never run under FlopCounterMode's dispatch mode (dynamo then recompiles on each
    # call until its recompile limit and falls back to eager for good: an earlier version of
    # this benchmark timed the eager network as "compiled" that way).
    import dataclasses

    from torch.utils.flop_counter import FlopCounterMode

    count_step = dataclasses.replace(step, model=net, cuda_graphs=False, loss_fn=None, step_graphs=False)
    flops = []
    # the model's FLOPs whatever kernels run its attention: counted on SDPA, whose formulas the
    # counter has (the triton op of DIFFKFC_TRAIN_ATTENTION=triton has none)
    attention = os.environ.pop("DIFFKFC_TRAIN_ATTENTION", None)
    try:
        for i, (b, emb) in enumerate(prepared):
            counter = FlopCounterMode(display=False)
            with counter:
                count_step(b.to(device, non_blocking=True), emb.to(device, non_blocking=True),
                           step_generator(step_seed(0, 10**6 + i, 0, 1), device))
            flops.append(float(counter.get_total_flops()))
    finally:
        if attention is not None:
            os.environ["DIFFKFC_TRAIN_ATTENTION"] = attention
    # Warm up on every prepared batch at least once: each padded length may need its own
    # JIT specialisation (Triton kernels, compiled graphs), which must not land in the timed steps.
    # CUDA graphs (cudagraph trees): a shape's first call warms up, its second records the graph
    # The last pass over the prepared batches goes through the timed path (the prefetch's side
    # stream and its allocator pool), so that no first use of it lands in the timed steps.
    warmup = max(args.warmup, (3 if step.cuda_graphs or step.step_graphs else 1) * len(prepared))
    last_pass = max(1, warmup - len(prepared))
    for i in range(1, last_pass):
        one(i)
    if warmup > last_pass:
        steps(last_pass, warmup - last_pass)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    frames = 0
    step_flops = 0.0
    for i in range(warmup, warmup + args.steps):
        frames += int(prepared[i % len(prepared)][0].lengths.sum())
        step_flops += flops[i % len(prepared)]
    if getattr(args, "turns", None) is not None:  # --take-turns: the others warmed up, the GPU ours alone
        args.turns.take()
    gc.collect()  # the warm-up's garbage (compilation, FLOP counting) is not the timed steps' to collect
    marks: list = []
    with GcWatch() as pauses:
        t0 = time.perf_counter()
        terms = steps(warmup, args.steps, marks)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        elapsed = time.perf_counter() - t0
    step_ms = StepClock.durations_ms(marks)
    if args.profile:
        profile_steps(steps, warmup + args.steps, args.profile, device)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device)
        peak_kind = "cuda_max_memory_allocated"
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        peak_kind = "process_max_rss"
    return {
        "preset": args.preset,
        "parameters": net.num_parameters(),
        "batch_size": args.batch_size,
        "data": args.data or f"synthetic {skeleton.name} {args.min_frames}..{args.max_frames} frames",
        "precision": "bf16" if amp is not None else "fp32",
        "path": path,
        "backend": "reference" if path == "reference" else (args.backend or "auto"),
        "loss": args.loss,
        "compiled": bool(path == "fast" and args.compile),
        "compile_mode": args.compile_mode if path == "fast" and args.compile else "",
        "inductor_options": inductor_options(args.inductor_options) if path == "fast" and args.compile else {},
        "compile_shapes": args.shapes if path == "fast" and args.compile else "",
        "compile_scope": (("model (the whole loss failed to compile)" if getattr(loss_fn, "fallback", None)
                           else args.compile_scope) if path == "fast" and args.compile else ""),
        "compile_failure": getattr(loss_fn, "fallback", None),
        "length_bucket": args.length_bucket,
        "pad_offset": args.pad_offset,
        "group_by_length": args.group_by_length,
        "ema_every": args.ema_every,
        "knobs": {k: v for k, v in sorted(os.environ.items()) if k.startswith(("DIFFKFC_", "TORCHINDUCTOR_"))},
        "step_graphs": _graph_report(step),
        "compile_counters": compile_counters() if path == "fast" and args.compile else {},
        "mean_padded_frames": sum(int(b.features.shape[1]) for b, _ in prepared) / len(prepared),
        "mean_frames": sum(float(b.lengths.float().mean()) for b, _ in prepared) / len(prepared),
        "weights": "random",
        "model_tflop_per_step": step_flops / args.steps / 1e12,
        "model_tflops": step_flops / elapsed / 1e12,
        "device": device_name(device),
        "steps": args.steps,
        "warmup": warmup,
        "ms_per_step": 1e3 * elapsed / args.steps,
        "step_ms": step_ms,
        "step_ms_median": float(np.median(step_ms)),
        "step_ms_max": max(step_ms),
        "gc_pauses": pauses.summary(),
        "steps_per_s": args.steps / elapsed,
        "samples_per_s": args.steps * args.batch_size / elapsed,
        "frames_per_s": frames / elapsed,
        "peak_memory_mib": peak / 2**20,
        "peak_memory_kind": peak_kind,
        "last_loss": float(terms["loss"]),
    }


class GcWatch:
    """Python's garbage collections while the steps are timed (``gc.callbacks``): how many, by
    generation, and their host time, so that a slow timed step can be told apart from a slow GPU."""

    def __enter__(self):
        self.events: list[tuple[int, float]] = []
        self._t = 0.0
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self._callback)
        return False

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t = time.perf_counter()
        else:
            self.events.append((int(info["generation"]), 1e3 * (time.perf_counter() - self._t)))

    def summary(self) -> dict:
        return {"collections": len(self.events), "oldest_generation": max((g for g, _ in self.events), default=-1),
                "ms": sum(ms for _, ms in self.events), "longest_ms": max((ms for _, ms in self.events), default=0.0)}


class StepClock:
    """Where each timed step begins: a CUDA event on the compute stream (the GPU's clock, so a
    step's time includes the GPU waiting for the host) or the host's clock on the CPU."""

    @staticmethod
    def mark(device: torch.device):
        if device.type == "cuda":
            event = torch.cuda.Event(enable_timing=True)
            event.record(torch.cuda.current_stream(device))
            return event
        return time.perf_counter()

    @staticmethod
    def durations_ms(marks: list) -> list[float]:
        """Milliseconds between consecutive marks (call after synchronising)."""
        if marks and isinstance(marks[0], torch.cuda.Event):
            return [a.elapsed_time(b) for a, b in zip(marks[:-1], marks[1:])]
        return [1e3 * (b - a) for a, b in zip(marks[:-1], marks[1:])]


def _warm_cache(args, prepared, one) -> dict:
    """``--warm-cache I/K``: one step of each batch whose padded length is the I-th, (I + K)-th, ...
    of the distinct lengths in the order they come (their compiles land in Inductor's on-disk
    cache, which a later run of the same settings reads back), nothing timed."""
    index, parts = args.warm_cache
    lengths = list(dict.fromkeys(int(b.features.shape[1]) for b, _ in prepared))
    mine = lengths[index::parts]
    t0 = time.perf_counter()
    for n in mine:
        i = next(j for j, (b, _) in enumerate(prepared) if int(b.features.shape[1]) == n)
        one(i)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    print(f"warm cache {index}/{parts}: padded lengths {mine} of {lengths} compiled in {seconds:.0f} s", flush=True)
    return {"preset": args.preset, "path": "fast", "warm_cache": f"{index}/{parts}", "padded_lengths": mine,
            "all_padded_lengths": lengths, "compile_s": seconds, "compile_counters": compile_counters()}


def compile_counters() -> dict:
    """Inductor's FX-graph and AOTAutograd cache hits and misses in this process (a run after
    ``--warm-cache`` runs should hit)."""
    try:
        from torch._dynamo.utils import counters
    except ImportError:  # pragma: no cover
        return {}
    keep = ("fxgraph_cache_hit", "fxgraph_cache_miss", "fxgraph_cache_bypass")
    out = {k: int(v) for k, v in counters["inductor"].items() if k in keep}
    out.update({f"aot_{k}": int(v) for k, v in counters["aot_autograd"].items()
                if k in ("autograd_cache_hit", "autograd_cache_miss", "autograd_cache_bypass")})
    return out


def _graph_report(step) -> dict | None:
    """With ``--step-graphs``: the shapes recorded, those left eager (a failed capture), replays."""
    g = getattr(step, "_graphs", None)
    if not step.step_graphs or g is None:
        return None
    return {"recorded": sum(e.graph is not None for e in g.graphs.values()),
            "eager": sum(e.graph is None for e in g.graphs.values()), "replays": g.replays}


def profile_steps(steps, start: int, n: int, device: torch.device) -> None:
    """Print the ops and kernels that take the time of ``n`` more steps (torch.profiler;
    ``steps(start, n)`` runs them)."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        t0 = time.perf_counter()
        steps(start, n)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        wall_us = 1e6 * (time.perf_counter() - t0)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(f"profile of {n} steps, sorted by {key}:")
    print(prof.key_averages().table(sort_by=key, row_limit=40, max_name_column_width=70))
    if device.type == "cuda":  # where the host's time goes (a launch-bound step)
        print(f"profile of {n} steps, sorted by cpu_time_total:")
        print(prof.key_averages().table(sort_by="cpu_time_total", row_limit=30, max_name_column_width=70))
        ops = sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))
        launches = sum(e.count for e in prof.key_averages() if e.key in ("cudaLaunchKernel", "cudaLaunchKernelExC",
                                                                           "cuLaunchKernel", "cuLaunchKernelEx"))
        print(f"per step: {ops / n:.0f} aten ops (nested included), {launches / n:.0f} kernel launches")
        print_kernel_classes(prof.key_averages(), n)
        print_gpu_timeline(prof.events(), n, wall_us)


# kernel name -> class of the step's GPU time (first match wins; the rest is "other")
KERNEL_CLASSES = (
    ("GEMM (cuBLAS)", ("nvjet", "gemm", "cutlass", "sm90_xmma", "ampere_")),
    ("attention (cuDNN / SDPA)", ("cudnn", "fmha", "flash", "attention")),
    ("attention (triton op)", ("_dma_fwd_kernel", "_dma_bwd")),
    ("DMA / DCT (CUDA kernels)", ("diffkfc::",)),
    ("optimizer (Adam, clipping)", ("multi_tensor_apply", "_foreach", "adam")),
    ("random numbers (ATen)", ("philox", "fused_dropout", "distribution_elementwise")),
    ("Inductor: dropout / LayerNorm / GELU", ("dropout", "layer_norm", "gelu")),
    ("Inductor: other reductions", ("triton_red", "triton_per")),
    ("Inductor: other pointwise", ("triton_poi",)),
    ("copies (memcpy / memset)", ("Memcpy", "Memset", "copy_")),
)


def print_kernel_classes(events, n: int) -> None:
    """The GPU time of ``n`` profiled steps by class of kernel (:data:`KERNEL_CLASSES`), per step."""
    totals: dict[str, float] = {}
    for e in events:
        us = getattr(e, "self_device_time_total", None) or getattr(e, "self_cuda_time_total", 0)
        if not us or e.key.startswith(("aten::", "cuda")):
            continue
        name = next((c for c, keys in KERNEL_CLASSES if any(k in e.key for k in keys)), "other")
        totals[name] = totals.get(name, 0.0) + us
    whole = sum(totals.values()) or 1.0
    print(f"GPU time per step by kernel class ({whole / n / 1e3:.2f} ms in all):")
    for name, us in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"  {name:40s} {us / n / 1e3:7.3f} ms  {100 * us / whole:5.1f} %")


GAP_BINS_US = (2.0, 10.0, 100.0)  # idle gaps on the GPU timeline: <= 2 µs, 2-10, 10-100, > 100


def print_gpu_timeline(events, n: int, wall_us: float, top: int = 5) -> None:
    """Where the GPU waits during ``n`` profiled steps: its device events (kernels, copies;
    every stream; not the profiler's annotations) merged into busy spans, the idle time
    between them by size of gap, and the longest gaps with the kernels on either side.
    ``wall_us``: the profiled steps' wall time (with the profiler's own overhead)."""
    from torch.autograd import DeviceType

    spans = sorted((e.time_range.start, e.time_range.end, e.name) for e in events
                   if getattr(e, "device_type", None) == DeviceType.CUDA and not getattr(e, "is_user_annotation", False)
                   and e.time_range.end > e.time_range.start)  # (a record_function range on the GPU: not work)
    if not spans:
        print("GPU timeline: no device events")
        return
    merged = [list(spans[0])]  # [start, end, name of the last event to end]
    gaps = []  # (idle µs, kernel before, kernel after)
    for start, end, name in spans[1:]:
        last = merged[-1]
        if start > last[1]:
            gaps.append((start - last[1], last[2], name))
            merged.append([start, end, name])
        elif end > last[1]:
            last[1], last[2] = end, name
    busy = sum(e - s for s, e, _ in merged)
    span = merged[-1][1] - merged[0][0]
    print(f"GPU timeline per step: {len(spans) / n:.1f} device events, busy {busy / n / 1e3:.3f} ms, idle between "
          f"them {(span - busy) / n / 1e3:.3f} ms (first to last event {span / n / 1e3:.3f} ms; wall with the "
          f"profiler {wall_us / n / 1e3:.3f} ms)")
    edges = (0.0,) + GAP_BINS_US + (float("inf"),)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = [g for g, _, _ in gaps if lo < g <= hi]
        label = f"> {lo:g} µs" if hi == float("inf") else f"{lo:g}-{hi:g} µs"
        print(f"  idle gaps {label:12s} {len(sel) / n:8.1f} a step, {sum(sel) / n / 1e3:7.3f} ms a step")
    for g, before, after in sorted(gaps, key=lambda t: -t[0])[:top]:
        print(f"  gap {g:9.1f} µs after {before[:60]!r} before {after[:60]!r}")


def print_table(row: dict) -> None:
    print(f"device: {row['device']}   torch {torch.__version__}")
    cols = [("preset", "{}"), ("path", "{}"), ("parameters", "{:,}"), ("batch_size", "{}"), ("precision", "{}"),
            ("ms_per_step", "{:.1f}"), ("steps_per_s", "{:.2f}"), ("samples_per_s", "{:.1f}"),
            ("model_tflops", "{:.2f}"), ("fraction_of_matmul", "{:.3f}"), ("peak_memory_mib", "{:.0f}")]
    cells = [fmt.format(row[k]) for k, fmt in cols]
    widths = [max(len(k), len(c)) for (k, _), c in zip(cols, cells)]
    print("  ".join(k.ljust(w) for (k, _), w in zip(cols, widths)))
    print("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
    grouping = f", batches grouped by length (runs of {row['group_by_length']})" if row.get("group_by_length") else ""
    print(f"data: {row['data']}{grouping}; mean length {row['mean_frames']:.1f} frames, padded to "
          f"{row['mean_padded_frames']:.1f}; {row['steps']} timed steps after {row['warmup']} warm-up (every prepared "
          f"batch at least once); peak memory = {row['peak_memory_kind']}; weights random")
    if row.get("step_ms"):
        ms = row["step_ms"]
        slow = max(range(len(ms)), key=ms.__getitem__)
        clock = "the host's clock" if row["device"].startswith("CPU") else "the GPU's clock"
        print(f"timed steps ({clock}): median {row['step_ms_median']:.2f} ms, "
              f"max {ms[slow]:.2f} ms (timed step {slow}), min {min(ms):.2f} ms")
    if row.get("gc_pauses"):
        g = row["gc_pauses"]
        print(f"garbage collections in the timed steps: {g['collections']} (oldest generation "
              f"{g['oldest_generation']}), {g['ms']:.1f} ms of host time, the longest {g['longest_ms']:.1f} ms")
    if row.get("step_graphs"):
        g = row["step_graphs"]
        print(f"step graphs: {g['recorded']} shapes recorded, {g['eager']} left eager (capture failed), "
              f"{g['replays']} replays")


def inductor_options(text: str) -> dict:
    """``key=value,key=value`` -> Inductor settings (ints, floats, true/false; else strings)."""
    out: dict = {}
    for item in filter(None, (t.strip() for t in (text or "").split(","))):
        if "=" not in item:
            raise SystemExit(f"bench_train: --inductor-options wants key=value items, got {item!r}")
        key, value = (t.strip() for t in item.split("=", 1))
        low = value.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
        else:
            try:
                out[key] = int(value)
            except ValueError:
                try:
                    out[key] = float(value)
                except ValueError:
                    out[key] = value
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small", choices=["paper", "small", "tiny"])
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=30, help="timed steps (default: 30)")
    p.add_argument("--warmup", type=int, default=5,
                   help="untimed steps first (default: 5; at least one per prepared batch)")
    p.add_argument("--data", default=None, help="a HumanML3D-format directory instead of synthetic batches")
    p.add_argument("--skeleton", default="t2m", help="skeleton of the synthetic batches (default: t2m, 263-d)")
    p.add_argument("--min-frames", type=int, default=40)
    p.add_argument("--max-frames", type=int, default=196)
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    p.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"],
                   help="the fast path's precision (the reference path is always fp32)")
    p.add_argument("--paths", default="fast,reference", help="comma list of fast, reference (same run)")
    p.add_argument("--compile", action="store_true", help="torch.compile the model on the fast path")
    p.add_argument("--backend", default=None, help="the fast path's operator backend (default: automatic)")
    p.add_argument("--inductor-options", default="",
                   help="Inductor settings for the compiled loss, key=value,... (e.g. combo_kernels=true)")
    p.add_argument("--compile-scope", default="loss", choices=["loss", "model"],
                   help="with --compile: the whole loss (network + forward process + kinematic losses, as "
                        "diffkfc train --compile) or the network only (as under DDP)")
    p.add_argument("--compile-mode", default="", help="torch.compile mode with --compile (e.g. reduce-overhead)")
    p.add_argument("--shapes", default="auto", choices=["auto", "static", "dynamic"],
                   help="with --compile: the lengths as diffkfc train compiles them (auto: the first padded "
                        "length static, then one dynamic-length graph), one static graph per padded length, "
                        "or one dynamic graph")
    p.add_argument("--warm-cache", default=None, metavar="I/K",
                   help="with --compile: compile only the I-th of every K distinct padded lengths (one step each, "
                        "nothing timed), filling Inductor's on-disk cache; K such runs side by side, then the timed "
                        "run reads the compiles back (--shapes static: a graph per length)")
    p.add_argument("--step-graphs", action="store_true",
                   help="the fast path's whole step (loss, backward, clipping, Adam) as one CUDA graph per batch "
                        "shape, as diffkfc train --step-graphs (with --compile: the default mode)")
    p.add_argument("--length-bucket", type=int, default=0, metavar="FRAMES",
                   help="pad batches so that frames + --pad-offset are a multiple of this (as diffkfc train "
                        "--length-bucket)")
    p.add_argument("--pad-offset", type=int, default=None, metavar="TOKENS",
                   help="tokens before the frames that --length-bucket aligns (default: the decoder's "
                        "DiffKFC.CONDITION_TOKENS, as diffkfc train; 0 = align the frames themselves)")
    p.add_argument("--group-by-length", type=int, default=0, metavar="G",
                   help="batches of similar length, as diffkfc train --group-by-length G: the timed batches are "
                        "evenly spaced over a run of G length-sorted batches (default 0: random batches)")
    p.add_argument("--loss", default="full", choices=["full", "simple"],
                   help="full (Eq. 3 + the kinematic terms, as diffkfc train) or simple (Eq. 3 only)")
    p.add_argument("--ema-every", type=int, default=TrainConfig.ema_every, metavar="K",
                   help=f"fold the weights into the EMA every K steps (default {TrainConfig.ema_every}, "
                        "as diffkfc train; 1 = every step)")
    p.add_argument("--take-turns", default=None, metavar="FOLDER",
                   help="one of --parties runs side by side on one GPU (benchmarks/timing_turns.py): compile and "
                        "warm up together, then time one at a time; FOLDER is theirs to share")
    p.add_argument("--parties", type=int, default=0, help="with --take-turns: how many runs share the GPU")
    p.add_argument("--json", default=None, help="write the result here")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="after timing, profile N more steps and print the top ops/kernels")
    args = p.parse_args(argv)
    if args.pad_offset is None:
        args.pad_offset = DiffKFC.CONDITION_TOKENS
    if args.pad_offset < 0:
        p.error("--pad-offset must be >= 0")
    if args.steps < 1 or args.warmup < 1:
        p.error("--steps and --warmup must be >= 1")
    if args.profile < 0:
        p.error("--profile must be >= 0")
    if args.ema_every < 1:
        p.error("--ema-every must be >= 1")
    if args.group_by_length < 0:
        p.error("--group-by-length must be >= 0")
    if args.take_turns and args.parties < 1:
        p.error("--take-turns needs --parties N (N >= 1: the runs that share the GPU)")
    if args.parties and not args.take_turns:
        p.error("--parties needs --take-turns FOLDER")
    if args.shapes != "auto" and not args.compile:
        p.error("--shapes needs --compile")
    if args.warm_cache is not None:
        try:
            index, parts = (int(x) for x in args.warm_cache.split("/"))
        except ValueError:
            p.error(f"--warm-cache wants I/K (e.g. 0/6), got {args.warm_cache!r}")
        if not 0 <= index < parts:
            p.error(f"--warm-cache I/K needs 0 <= I < K, got {args.warm_cache!r}")
        if not args.compile:
            p.error("--warm-cache needs --compile")
        if args.paths.replace(" ", "") != "fast":
            p.error("--warm-cache fills the fast path's compile cache: use it with --paths fast")
        if args.take_turns:
            p.error("--warm-cache times nothing: it takes no --take-turns")
        args.warm_cache = (index, parts)
    if args.shapes == "static":  # a graph per padded length: Dynamo must keep them all
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from dynamo_limits import raise_recompile_limit

        raise_recompile_limit(32)
    if args.step_graphs and args.compile_mode in ("reduce-overhead", "max-autotune"):
        p.error(f"--step-graphs records the whole step as one CUDA graph; --compile-mode {args.compile_mode} "
                "would record graphs inside it")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_sample import matmul_rate

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    args.turns = None
    if args.take_turns:
        from timing_turns import TimingTurns

        args.turns = TimingTurns(args.take_turns, args.parties).start()
    try:
        return _main(args, p, device, matmul_rate)
    finally:
        if args.turns is not None:
            args.turns.finish()


def _main(args, p, device, matmul_rate) -> int:
    def measure_rate() -> dict:
        rate = matmul_rate(device)
        print(f"measured matmul rate: {rate['tflops']:.1f} TFLOP/s ({rate['dtype']} {rate['n']}²)")
        return rate

    if args.warm_cache is not None:  # compiles only: no rate, no timing
        row = run(args, "fast")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "results": [row]}, fh, indent=2)
        return 0
    # with --take-turns the rate is measured in this party's turn (the others' compiles and warm-up
    # steps would share the GPU before it), after the timed steps
    rate = None if args.turns is not None else measure_rate()
    rows = []
    for path in [x.strip() for x in args.paths.split(",") if x.strip()]:
        if path not in ("fast", "reference"):
            p.error(f"--paths: unknown path {path!r}")
        row = run(args, path)
        if args.turns is not None:
            row["timing_turns"] = dict(args.turns.report)
        rows.append(row)
        if rate is not None:
            row["fraction_of_matmul"] = row["model_tflops"] / rate["tflops"]
            print_table(row)
    if rate is None:
        rate = measure_rate()
        for row in rows:
            row["fraction_of_matmul"] = row["model_tflops"] / rate["tflops"]
            print_table(row)
    fast = next((r for r in rows if r["path"] == "fast"), None)
    ref = next((r for r in rows if r["path"] == "reference"), None)
    ratio = ref["ms_per_step"] / fast["ms_per_step"] if fast and ref else None
    if ratio:
        print(f"fast path {fast['ms_per_step']:.1f} ms/step vs reference {ref['ms_per_step']:.1f} ms/step: "
              f"{ratio:.2f}x (same run)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "python": sys.version.split()[0],
                       "matmul": rate, "ratio_reference_over_fast": ratio, "results": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
