"""Where one Gauss–Newton correction of the world-space keyframe guidance spends its time.

    python benchmarks/profile_world.py [--batch 1] [--keyframes 11] [--dense auto|on|off]

Builds the targets of ``bench_sample.py``'s ``paper+world`` case (t2m, 196 frames, a
keyframe every ``196 // 10`` frames, placed on the root path of a slow random motion; the
keyframe slots bucketed to a power of two as in a recorded loop), then for one correction
(:func:`diffkfc.sampling.guidance.world_correction`, the sampler's CG iterations) prints:

* the non-view ATen calls it makes (``TorchDispatchMode``), by operator;
* its time eagerly and, on CUDA, replayed as a CUDA graph (the sampler's recorded loop);
* the profiler's table of its kernels (device time first on a GPU) and their count.
"""
from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode

from diffkfc.data import features_to_placement
from diffkfc.model import Keyframes
from diffkfc.sampling import SampleSettings
from diffkfc.sampling import guidance as G
from diffkfc.sampling import world_linear

_VIEWS = {"view", "unsqueeze", "expand", "slice", "select", "t", "transpose", "permute", "alias", "_unsafe_view",
          "squeeze", "unflatten", "as_strided", "detach", "split", "unbind", "lift_fresh", "_reshape_alias",
          "diagonal", "flatten", "reshape"}


class _Count(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name not in _VIEWS:
            self.calls[name] += 1
        return func(*args, **(kwargs or {}))


def make_targets(batch: int, n: int, keyframes: int, device: torch.device, seed: int = 0):
    """``(targets, x)``: placed keyframes every ``n // keyframes`` frames and a random
    normalised motion ``x`` (float64), t2m features with zero mean and unit std."""
    d = 263
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(batch, n, dtype=torch.bool)
    mask[:, :: max(1, n // keyframes)] = True
    values = torch.randn(batch, n, d, generator=g)
    kf = Keyframes(mask, values).with_placement(features_to_placement(0.05 * values, "t2m"))
    pad = torch.ones(batch, n, dtype=torch.bool)
    smooth = SampleSettings().kf_guidance_smooth
    targets = G.WorldTargets(kf.to(device), torch.zeros(d), torch.ones(d), "t2m", pad=pad.to(device),
                             smooth=smooth, bucket=True)
    x = torch.randn(batch, n, d, generator=g, dtype=torch.float64).to(device) * 0.5
    return targets, x


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_ms(fn, device: torch.device, reps: int) -> float:
    times = []
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--length", type=int, default=196)
    p.add_argument("--keyframes", type=int, default=10, help="a keyframe every length // KEYFRAMES frames")
    p.add_argument("--iters", type=int, default=SampleSettings().kf_guidance_iters, help="CG iterations")
    p.add_argument("--dense", default="auto", choices=["auto", "on", "off"],
                   help="the normal matrix itself (on), factored (off), or the default choice")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--rows", type=int, default=25, help="rows of the kernel table")
    args = p.parse_args(argv)
    for name in ("batch", "length", "keyframes", "iters", "reps", "rows"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")

    device = torch.device(args.device)
    targets, x = make_targets(args.batch, args.length, args.keyframes, device)
    k, j = targets.idx.shape[1], targets.joints.shape[2]
    m = 3 * j * k
    if args.dense != "auto":  # the choice normal_map makes by default, overridden
        world_linear.dense_normal_matrix = lambda rows, size, dev: args.dense == "on"
    dense = world_linear.dense_normal_matrix(args.batch, m, device)
    print(f"device: {torch.cuda.get_device_name(device) if device.type == 'cuda' else 'cpu'}; torch {torch.__version__}")
    print(f"batch {args.batch}, {args.length} frames, {k} keyframe slots, J {j}, M = 3 J K = {m}, "
          f"{args.iters} CG iterations, normal matrix {'itself' if dense else 'factored'}")

    def correction():
        return G.world_correction(x, targets, args.iters)

    correction()  # warm-up (cuBLAS handles, caches)
    with _Count() as count:
        correction()
    calls = sum(count.calls.values())
    top = ", ".join(f"{name} {c}" for name, c in count.calls.most_common(12))
    print(f"ATen calls per correction (non-view): {calls} ({top})")

    eager = _median_ms(correction, device, args.reps)
    print(f"eager: {eager:.3f} ms per correction (median of {args.reps})")
    if device.type == "cuda":
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(2):
                correction()
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            correction()
        replay = _median_ms(graph.replay, device, args.reps)
        print(f"CUDA graph replay: {replay:.3f} ms per correction (median of {args.reps})")

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    _sync(device)
    with profile(activities=acts) as prof:
        correction()
        _sync(device)
    if device.type == "cuda":
        kernels = [e for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]
        total_us = sum(e.device_time for e in kernels)
        print(f"kernels per correction: {len(kernels)}, {total_us:.1f} µs of device time "
              f"({total_us / max(len(kernels), 1):.2f} µs each on average)")
    sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(prof.key_averages().table(sort_by=sort, row_limit=args.rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
