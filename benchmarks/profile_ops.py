"""Per-kernel profile of the diffkfc ops (torch.profiler), to see where a call's time goes.

    python benchmarks/profile_ops.py [--backend cuda] [--window 2] [--density 0.05] [--dtype float32]

Profiles forward + backward of ``dilated_mask_attention`` at the model's shape
(B 64, H 8, N 196, Dh 64) and one ``dct_smoothness`` call (B 64), and prints the profiler's
table of the most expensive kernels / ops (device time first on a GPU). Optional
``--trace FILE`` writes a Chrome trace.
"""
from __future__ import annotations

import argparse
import sys

import torch
from torch.profiler import ProfilerActivity, profile

import diffkfc.ops as ops


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--backend", default=None, help="diffkfc backend (default: the automatic choice)")
    p.add_argument("--shape", default="64,8,196,64", help="B,H,N,Dh")
    p.add_argument("--window", type=int, default=2)
    p.add_argument("--density", type=float, default=0.05, help="fraction of valid tokens")
    p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--rows", type=int, default=15, help="rows of the table")
    p.add_argument("--trace", default=None, help="write a Chrome trace here")
    args = p.parse_args(argv)

    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    b, h, n, dh = (int(s) for s in args.shape.split(","))
    backend = args.backend or ops.choose_backend("dilated_mask_attention", device)
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(b, h, n, dh, generator=g).to(device, dtype).requires_grad_(True) for _ in range(3))
    valid = (torch.rand(b, n, generator=g) < args.density).to(device)
    grad = torch.randn(b, h, n, dh, generator=g).to(device, dtype)
    x = torch.randn(b, 196, 263, generator=g).to(device)
    key_idx = torch.randint(0, 196, (b, 10), generator=g).to(device)
    key_val = torch.randn(b, 10, 263, generator=g).to(device)

    def step():
        with ops.backend(backend):
            out = ops.dilated_mask_attention(q, k, v, valid, args.window)
            torch.autograd.grad(out, (q, k, v), grad)
            ops.dct_smoothness(x, key_idx, key_val, 5, 4)

    for _ in range(3):  # warm-up: compile / autotune / caches
        step()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    if device.type == "cuda":
        torch.cuda.synchronize()
    with profile(activities=acts) as prof:
        for _ in range(args.iters):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize()
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device {name}; backend {backend}; B{b} H{h} N{n} Dh{dh} w={args.window} valid={args.density:.0%} "
          f"{args.dtype}; {args.iters} iterations of DMA fwd+bwd and one DCT call (B{b})")
    sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(prof.key_averages().table(sort_by=sort, row_limit=args.rows, max_name_column_width=60))
    if args.trace:
        prof.export_chrome_trace(args.trace)
    return 0


if __name__ == "__main__":
    sys.exit(main())
