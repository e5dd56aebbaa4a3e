"""The decoder's attention at training shapes: GPU time of ``scaled_dot_product_attention``
forward and forward + backward per SDPA kernel, key mask and attention dropout.

The training step spends ~17 % of its GPU time in cuDNN's attention (17 calls per step:
8 self-attention, 8 cross-attention, the global DMA block). This isolates what that costs:
the boolean key mask (``[B, 1, 1, N]``, as :func:`diffkfc.model.layers.sdpa_key_mask` builds
it; also as an additive float bias), the attention dropout (``dropout_p``), and the token count against the kernels' tiles
(a length bucket of 32 frames plus the decoder's two condition tokens gives 130, 162, …).

``triton`` is :func:`diffkfc.triton.attention.key_masked_attention` (the boolean key mask;
dropout drawn in its kernels), the candidate replacement of cuDNN's attention in training.

GPU time is the sum of the CUDA kernels' times under ``torch.profiler`` over ``--iters``
calls (launch overhead left out), so the rows compare kernels, not Python. A diagnostic of
one PyTorch op's kernels, not a benchmark of ours: the op is the pure-PyTorch path itself,
so there is no fast / reference ratio to print (``bench_train.py`` times the step it sits in).

    python benchmarks/bench_attention.py                        # B 64, H 8, Dh 64, bf16
    python benchmarks/bench_attention.py --tokens 128,130,136 --json out.json
    python benchmarks/bench_attention.py --tokens 128,160,192 --masks bool --kernels default,triton --key-delta -2
"""
from __future__ import annotations

import argparse
import json
import sys

import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

KERNELS = {"default": None, "cudnn": SDPBackend.CUDNN_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
           "flash": SDPBackend.FLASH_ATTENTION, "triton": "triton"}


def self_us(event) -> float:
    """A profiler row's own GPU time in µs (each kernel counted once, not again under the op
    or autograd node that launched it)."""
    return getattr(event, "self_device_time_total", None) or getattr(event, "self_cuda_time_total", 0)


def gpu_ms(fn, iters: int) -> float:
    """Mean GPU kernel time of one ``fn()`` call, in ms."""
    from torch.profiler import ProfilerActivity, profile

    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    total_us = sum(self_us(e) for e in prof.key_averages())
    return total_us / iters / 1e3


def case(b: int, h: int, n: int, dh: int, *, masked: str, dropout: float, kernel: str, backward: bool,
         iters: int, dtype: torch.dtype, keys: int | None = None, packed: bool = False) -> float | None:
    """``n`` queries against ``keys`` keys (default ``n``; the decoder's cross-attention has
    ``n - 2``). ``packed``: q, k, v are views of one ``[B, N, 3, H, Dh]`` tensor and the output's
    gradient is laid out as ``[B, N, H, Dh]``, as in the decoder's self-attention."""
    if kernel == "triton" and masked == "float":
        return None  # the triton op takes the boolean key mask only
    nk = n if keys is None else keys
    if packed and nk != n:
        return None
    g = torch.Generator(device="cuda").manual_seed(0)
    if packed:
        qkv = torch.randn(b, n, 3, h, dh, device="cuda", dtype=dtype, generator=g, requires_grad=backward)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
    else:
        q = torch.randn(b, h, n, dh, device="cuda", dtype=dtype, generator=g, requires_grad=backward)
        k, v = (torch.randn(b, h, nk, dh, device="cuda", dtype=dtype, generator=g, requires_grad=backward)
                for _ in range(2))
    mask = key_valid = None
    if masked != "none":  # a few padded keys in every row, as in a length-grouped batch
        lengths = nk - torch.randint(0, 8, (b,), device="cuda", generator=g)
        key_valid = torch.arange(nk, device="cuda")[None, :] < lengths[:, None]
        mask = key_valid[:, None, None, :]
        if masked == "float":  # the same mask as an additive bias (0 / -inf)
            mask = torch.zeros(mask.shape, device="cuda", dtype=dtype).masked_fill(~mask, float("-inf"))
    grad = torch.randn_like(q) if backward else None
    if backward and packed:
        grad = torch.randn(b, n, h, dh, device="cuda", dtype=dtype, generator=g).transpose(1, 2)

    def call():
        if kernel == "triton":
            from diffkfc.triton.attention import key_masked_attention

            out = key_masked_attention(q, k, v, key_valid, dropout_p=dropout)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
        if backward:
            out.backward(grad)

    def run():
        if kernel == "triton":
            call()
        elif KERNELS[kernel] is None:
            call()
        else:
            with sdpa_kernel([KERNELS[kernel]]):
                call()

    try:
        return gpu_ms(run, iters)
    except RuntimeError as err:  # no kernel of this kind for the case
        print(f"  ({kernel}, mask={masked}, dropout={dropout}: {str(err).splitlines()[0][:100]})", file=sys.stderr)
        return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--head-dim", type=int, default=64)
    p.add_argument("--tokens", default="128,130,136,162,198", help="comma list of sequence lengths")
    p.add_argument("--kernels", default="default,cudnn,efficient,flash")
    p.add_argument("--dropout", type=float, default=0.1, help="the training dropout (default 0.1)")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--masks", default="none,bool,float", help="comma list of none, bool, float")
    p.add_argument("--key-delta", type=int, default=0,
                   help="keys = tokens + this (-2: the decoder's cross-attention to the N-frame memory)")
    p.add_argument("--packed", action="store_true",
                   help="q, k, v as views of one [B, N, 3, H, Dh] projection (the self-attention's layout)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("needs a CUDA device")
    try:
        tokens = [int(t) for t in a.tokens.split(",")]
    except ValueError:
        p.error(f"--tokens must be a comma list of integers, got {a.tokens!r}")
    if not set(a.masks.split(",")) <= {"none", "bool", "float"}:
        p.error(f"--masks must be a comma list of none, bool, float, got {a.masks!r}")
    kernels = a.kernels.split(",")
    bad = [k for k in kernels if k not in KERNELS]
    if bad:
        p.error(f"--kernels: unknown {bad}; choose from {sorted(KERNELS)}")
    print(f"device: {torch.cuda.get_device_name()}  torch {torch.__version__}  B {a.batch} H {a.heads} "
          f"Dh {a.head_dim} bf16, keys = tokens {a.key_delta:+d}{', packed q k v' if a.packed else ''}; "
          f"GPU ms per call (kernels only)")
    print(f"{'tokens':>6} {'mask':>5} {'dropout':>7} {'kernel':>9} {'fwd':>8} {'fwd+bwd':>8}")
    rows = []
    for n in tokens:
        for masked in a.masks.split(","):
            for dropout in (0.0, a.dropout):
                for kern in kernels:
                    r = {"tokens": n, "masked": masked, "dropout": dropout, "kernel": kern}
                    for bwd in (False, True):
                        r["fwdbwd_ms" if bwd else "fwd_ms"] = case(
                            a.batch, a.heads, n, a.head_dim, masked=masked, dropout=dropout, kernel=kern,
                            backward=bwd, iters=a.iters, dtype=torch.bfloat16, keys=n + a.key_delta,
                            packed=a.packed)
                    rows.append(r)
                    f = lambda x: "-" if x is None else f"{x:.4f}"  # noqa: E731
                    print(f"{n:>6} {masked:>5} {dropout:>7} {kern:>9} {f(r['fwd_ms']):>8} "
                          f"{f(r['fwdbwd_ms']):>8}", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"device": torch.cuda.get_device_name(), "torch": torch.__version__, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
