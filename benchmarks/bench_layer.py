"""The decoder's layers at training shapes, compiled: GPU time of forward + backward per
variant of the two things that decide their non-GEMM time, the attention kernels
(``DIFFKFC_TRAIN_ATTENTION``: cuDNN's SDPA or the triton op with dropout in its kernels) and
Inductor's random numbers (``fallback_random``: dropout from ATen's kernel, four numbers a
Philox call, instead of one Philox call per element fused into Inductor's own kernels),
Inductor's mix-order reductions (``triton.mix_order_reduction``: the LayerNorm
backward's row and column sums as one kernel; the training step turns them off for its
dynamic-length graph, :func:`diffkfc.training.losses.inductor_workarounds`), and the dropout
of the residual branches and the FFN (``native``: ``torch.nn.Dropout`` as Inductor compiles
it; ``hash``: the counter-hash masks of :mod:`diffkfc.model.dropout`, seeds passed in).

Each variant compiles the same ``--layers`` pre-norm :class:`diffkfc.model.layers.Decoder`
(paper preset widths, dropout 0.1) under bf16 autocast, as the training step does, and
times ``loss.backward()`` of its output over ``--iters`` calls (GPU kernel time under
``torch.profiler``: the rows compare kernels, not Python). A diagnostic for choosing the
training step's defaults; ``bench_train.py`` times the step itself.

    python benchmarks/bench_layer.py                      # B 64, 160 tokens, 2 layers
    python benchmarks/bench_layer.py --variants sdpa:0,triton:1,sdpa:0:0 --tokens 130
    python benchmarks/bench_layer.py --variants sdpa:0:0:native,sdpa:0:0:hash
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_attention import gpu_ms, self_us  # noqa: E402

from diffkfc.model.config import model_config  # noqa: E402
from diffkfc.model.dropout import number_sites  # noqa: E402
from diffkfc.model.layers import Decoder  # noqa: E402


ATTENTIONS = ("sdpa", "triton", "triton_opaque")
DROPOUTS = ("native", "hash")


def run_variant(attention: str, fallback_random: bool, mix_order: bool, a: argparse.Namespace,
                dropout: str = "native") -> dict:
    # triton_opaque: the triton op as an opaque custom_op (DIFFKFC_TRITON_ATTENTION_OPAQUE=1)
    os.environ["DIFFKFC_TRAIN_ATTENTION"] = attention.split("_")[0]
    os.environ["DIFFKFC_TRITON_ATTENTION_OPAQUE"] = "1" if attention == "triton_opaque" else "0"
    torch._dynamo.reset()
    cfg = model_config("paper", dropout=a.dropout)
    torch.manual_seed(0)
    net = Decoder(d_model=cfg.d_model, num_heads=cfg.num_heads, ffn_dim=cfg.ffn_dim, num_layers=a.layers,
                  dropout=cfg.dropout, activation=cfg.activation, norm_first=cfg.norm_first).cuda().train()
    sites = number_sites(net)
    seeds = torch.randint(-(1 << 31), (1 << 31) - 1, (sites,), device="cuda", dtype=torch.int32) \
        if dropout == "hash" else None
    b, n, m = a.batch, a.tokens, a.tokens - 2
    x = torch.randn(b, n, cfg.d_model, device="cuda", requires_grad=True)
    memory = torch.randn(b, m, cfg.d_model, device="cuda", requires_grad=True)
    lengths = torch.randint(max(1, m - 31), m + 1, (b,), device="cuda")  # a length bucket's padding
    memory_mask = torch.arange(m, device="cuda")[None, :] < lengths[:, None]
    key_mask = torch.cat([torch.ones(b, 2, dtype=torch.bool, device="cuda"), memory_mask], dim=1)
    options = {"fallback_random": fallback_random}
    from torch._inductor import config as inductor_config

    if hasattr(inductor_config.triton, "mix_order_reduction"):
        options["triton.mix_order_reduction"] = mix_order
    fn = torch.compile(net, options=options)

    def step():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = fn(x, key_mask, memory, memory_mask, None, seeds)
        out.float().square().mean().backward()

    step()  # compile outside the timed calls
    ms = gpu_ms(step, a.iters)
    if a.profile:
        profile_rows(step, a.iters, a.profile)
    return {"attention": attention, "fallback_random": fallback_random, "mix_order_reduction": mix_order,
            "dropout": dropout, "ms": ms, "ms_per_layer": ms / a.layers}


def profile_rows(step, iters: int, rows: int) -> None:
    """The GPU time of one ``step()`` by kernel class, then its ``rows`` costliest kernels."""
    from bench_train import print_kernel_classes
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            step()
        torch.cuda.synchronize()
    events = prof.key_averages()
    print_kernel_classes(events, iters)
    kernels = [e for e in events if not e.key.startswith(("aten::", "cuda"))]
    for e in sorted(kernels, key=self_us, reverse=True)[:rows]:
        print(f"    {self_us(e) / iters:8.1f} us  x{e.count / iters:4.1f}  {e.key[:110]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--tokens", type=int, default=160, help="decoder tokens (frames + 2); memory = tokens - 2")
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--variants", default="sdpa:0,triton:0,sdpa:1,triton:1,sdpa:0:0",
                   help="comma list of attention:fallback_random[:mix_order_reduction[:dropout]] (attention: sdpa | "
                        "triton | triton_opaque, the triton op as an opaque custom_op; 0 | 1; mix-order "
                        "reductions default 1; dropout native (default) | hash)")
    p.add_argument("--profile", type=int, default=0, metavar="ROWS",
                   help="also print each variant's GPU time by kernel class and its ROWS costliest kernels")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    variants = []
    for v in a.variants.split(","):
        parts = v.split(":")
        att, fr, mix, drop = parts + ["1", "native"][len(parts) - 2:] if 2 <= len(parts) <= 4 else ("", "", "", "")
        if att not in ATTENTIONS or fr not in ("0", "1") or mix not in ("0", "1") or drop not in DROPOUTS:
            p.error(f"--variants: each item is attention:fallback_random[:mix_order_reduction[:dropout]] "
                    f"({'|'.join(ATTENTIONS)}:0|1[:0|1[:{'|'.join(DROPOUTS)}]]), got {v!r}")
        variants.append((att, fr == "1", mix == "1", drop))
    if not torch.cuda.is_available():
        p.error("needs a CUDA device")
    from diffkfc.triton.dma import dropout_draws
    print(f"device: {torch.cuda.get_device_name()}  torch {torch.__version__}  B {a.batch}  tokens {a.tokens}  "
          f"layers {a.layers}  dropout {a.dropout}  triton dropout draws "
          f"{dropout_draws()}  (GPU ms, forward + backward)")
    rows = []
    for att, fr, mix, drop in variants:
        row = run_variant(att, fr, mix, a, drop)
        rows.append(row)
        print(f"attention {att:6s}  fallback_random {int(fr)}  mix_order_reduction {int(mix)}  dropout {drop:6s}  "
              f"{row['ms']:.3f} ms  ({row['ms_per_layer']:.3f} a layer)", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"device": torch.cuda.get_device_name(), "torch": torch.__version__, "args": vars(a),
                       "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
