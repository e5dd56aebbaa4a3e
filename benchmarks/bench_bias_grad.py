"""A linear layer's bias gradient at training shapes: the column sum of a ``[rows, C]`` bf16
gradient, as Inductor compiles it and as ``DIFFKFC_BIAS_GRAD=1`` runs it.

At the ``paper`` size the model has 88 linear layers with a bias that take the switch (56 of
them in the decoder), each a sum over B 64 × ~134 tokens: 8,576 rows of 512, 1,024 or 1,536
columns. Rows, each timed on the same tensor:

- ``inductor``: ``g.sum(0).float()`` compiled (what autocast's bias gradient is in the
  compiled step without the switch: a Triton reduction over the outer dimension);
- ``aten``: :func:`diffkfc.model.bias.bias_grad` (ATen's reduction kernel, float32 out: the switch);
- ``mm``: ``ones[1, rows] @ g`` on cuBLAS (another way to the same sums);
- ``floor``: the bytes the sum reads at the copy rate measured here (``g.clone()``: 2× the bytes).

``--layer-norm`` adds the same question for a LayerNorm's weight and bias gradients (the
other outer reductions of the step: 23 a step at ~20 µs on an H100 and an H200), float32 rows as the
residual stream's: ``ln_inductor`` (``Σ dy·x̂`` and ``Σ dy`` compiled, x̂ from the saved mean
and rstd), ``ln_aten`` (ATen's ``native_layer_norm_backward`` with only those two outputs),
``ln_floor`` (their 2 × 4 bytes an element at the copy rate).

``--forward`` adds the forward's question (``DIFFKFC_SPLIT_BIAS``): a biased linear layer and
the GELU after it, compiled on bf16 tensors, as Inductor writes it by default (``addmm``: the
bias in cuBLAS's epilogue) and with the bias added after a plain product (``mm_add``: the add
fused with the GELU), and the product alone (``mm``), at ``--rows`` × the model's
(in, out) widths ``--widths``.

GPU time is the kernels' own time under ``torch.profiler`` over ``--iters`` calls
(``bench_attention.gpu_ms``); on the CPU the host time of a call. Every row is checked
against the float64 sum first.

    python benchmarks/bench_bias_grad.py
    python benchmarks/bench_bias_grad.py --rows 8576 --cols 512,1024 --layer-norm --json out.json
    python benchmarks/bench_bias_grad.py --rows 8576,12544 --forward
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dynamo_limits import raise_recompile_limit  # noqa: E402  (the compiled rows: one graph per shape)


def host_ms(fn, iters: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return 1e3 * (time.perf_counter() - t0) / iters


def variants() -> dict:
    from diffkfc.model.bias import bias_grad

    compiled = torch.compile(lambda g: g.sum(0).float(), dynamic=False)
    return {
        "inductor": compiled,
        "aten": lambda g: bias_grad(g, torch.float32),
        "mm": lambda g: (torch.ones(1, g.shape[0], dtype=g.dtype, device=g.device) @ g)[0].float(),
    }


def ln_variants() -> dict:
    """A LayerNorm's weight and bias gradients from ``dy``, ``x`` and the forward's mean / rstd."""
    def inductor(dy, x, mean, rstd):
        xhat = (x - mean) * rstd
        return (dy * xhat).sum(0), dy.sum(0)

    def aten(dy, x, mean, rstd):
        d = x.shape[-1]
        ones = x.new_ones(d)
        _, dw, db = torch.ops.aten.native_layer_norm_backward(dy, x, [d], mean, rstd, ones, ones,
                                                              [False, True, True])
        return dw, db

    return {"ln_inductor": torch.compile(inductor, dynamic=False), "ln_aten": aten}


def forward_variants() -> dict:
    """A linear layer with its bias and the GELU after it, three ways (each compiled alone)."""
    import torch.nn.functional as F

    def addmm(x, w, b):
        return F.gelu(F.linear(x, w, b))

    def mm_add(x, w, b):
        return F.gelu(F.linear(x, w) + b)

    def mm(x, w, b):
        return F.linear(x, w)

    return {k: torch.compile(f, dynamic=False) for k, f in
            (("addmm", addmm), ("mm_add", mm_add), ("mm", mm))}


def forward_rows(rows, widths, timer, iters, device) -> list[dict]:
    out = []
    fns = forward_variants()
    print(f"{'rows':>6} {'in':>5} {'out':>5} " + " ".join(f"{k:>9}" for k in fns) + "   (linear + GELU, bf16)")
    for r in rows:
        for c_in, c_out in widths:
            g = torch.Generator(device=device).manual_seed(0)
            x = torch.randn(r, c_in, device=device, generator=g).to(torch.bfloat16)
            w = (torch.randn(c_out, c_in, device=device, generator=g) / c_in ** 0.5).to(torch.bfloat16)
            b = torch.randn(c_out, device=device, generator=g).to(torch.bfloat16)
            want = torch.nn.functional.gelu(x.float() @ w.float().t() + b.float())
            row = {"rows": r, "in": c_in, "out": c_out}
            for k, fn in fns.items():
                got = fn(x, w, b).float()
                ref = want if k != "mm" else x.float() @ w.float().t()
                if not torch.allclose(got, ref, rtol=3e-2, atol=3e-2):
                    raise RuntimeError(f"bench_bias_grad: {k} gives the wrong outputs at [{r}, {c_in} -> {c_out}]")
                row[k + "_us"] = 1e3 * timer(lambda: fn(x, w, b), iters)
            out.append(row)
            print(f"{r:>6} {c_in:>5} {c_out:>5} " + " ".join(f"{row[k + '_us']:>9.2f}" for k in fns), flush=True)
    return out


def ln_rows(rows, cols, timer, iters, device) -> list[dict]:
    out = []
    fns = ln_variants()
    print(f"{'rows':>6} {'cols':>5} {'MB':>6} " + " ".join(f"{k:>11}" for k in fns) + f" {'ln_floor':>8}")
    for r in rows:
        for c in cols:
            x = torch.randn(r, c, device=device) * 2 + 0.5
            dy = torch.randn(r, c, device=device)
            _, mean, rstd = torch.native_layer_norm(x, [c], None, None, 1e-5)
            xhat = ((x.double() - x.double().mean(-1, keepdim=True))
                    / (x.double().var(-1, unbiased=False, keepdim=True) + 1e-5).sqrt())
            want = ((dy.double() * xhat).sum(0), dy.double().sum(0))
            row = {"rows": r, "cols": c, "mbytes": 2 * x.numel() * 4 / 1e6}
            for k, fn in fns.items():
                got = fn(dy, x, mean, rstd)
                if not all(torch.allclose(g.double(), w, rtol=1e-3, atol=1e-2) for g, w in zip(got, want)):
                    raise RuntimeError(f"bench_bias_grad: {k} gives the wrong sums at [{r}, {c}]")
                row[k + "_us"] = 1e3 * timer(lambda: fn(dy, x, mean, rstd), iters)
            row["ln_floor_us"] = 1e3 * timer(lambda: torch.cat([x, dy]).clone(), iters) / 4  # cat + clone: 4 passes
            out.append(row)
            print(f"{r:>6} {c:>5} {row['mbytes']:>6.1f} " + " ".join(f"{row[k + '_us']:>11.2f}" for k in fns)
                  + f" {row['ln_floor_us']:>8.2f}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", default="8192,8576,10240,12288", help="comma list of B·tokens (default: B 64 × 128..192)")
    p.add_argument("--cols", default="512,1024,1536", help="comma list of output widths")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda when available)")
    p.add_argument("--layer-norm", action="store_true", help="also a LayerNorm's weight and bias gradients")
    p.add_argument("--forward", action="store_true", help="also a biased linear layer + GELU: addmm against mm + add")
    p.add_argument("--widths", default="512:1536,512:512,512:1024,1024:512",
                   help="with --forward: comma list of in:out widths (default: the decoder's)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    try:
        rows = [int(r) for r in a.rows.split(",")]
        cols = [int(c) for c in a.cols.split(",")]
    except ValueError:
        p.error(f"--rows and --cols must be comma lists of integers, got {a.rows!r} / {a.cols!r}")
    try:
        widths = [tuple(int(v) for v in w.split(":")) for w in a.widths.split(",")]
    except ValueError:
        widths = []
    if not widths or any(len(w) != 2 or min(w) < 1 for w in widths):
        p.error(f"--widths must be a comma list of in:out pairs of positive integers, got {a.widths!r}")
    if min(rows + cols) < 1 or a.iters < 1:
        p.error("--rows, --cols and --iters must be >= 1")
    device = torch.device(a.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    raise_recompile_limit(len(rows) * max(len(cols), len(widths)) + 1)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    if device.type == "cuda":
        from bench_attention import gpu_ms as timer
        name = torch.cuda.get_device_name(device)
    else:
        timer, name = host_ms, "CPU"
    fns = variants()
    print(f"device: {name}  torch {torch.__version__}; bf16 gradient [rows, cols] summed over rows, "
          f"{'GPU kernel' if device.type == 'cuda' else 'host'} µs per call")
    print(f"{'rows':>6} {'cols':>5} {'MB':>6} " + " ".join(f"{k:>9}" for k in fns) + f" {'floor':>7}")
    out = []
    for r in rows:
        for c in cols:
            g = torch.randn(r, c, device=device).to(torch.bfloat16)
            want = g.double().sum(0)
            row = {"rows": r, "cols": c, "mbytes": g.numel() * 2 / 1e6}
            for k, fn in fns.items():
                got = fn(g)
                if not torch.allclose(got.double(), want, rtol=2e-2, atol=0.5):
                    raise RuntimeError(f"bench_bias_grad: {k} gives the wrong sums at [{r}, {c}]")
                row[k + "_us"] = 1e3 * timer(lambda: fn(g), a.iters)
            copy_us = 1e3 * timer(lambda: g.clone(), a.iters)
            row["floor_us"] = copy_us / 2  # the sum reads the bytes once; the copy reads and writes them
            out.append(row)
            print(f"{r:>6} {c:>5} {row['mbytes']:>6.1f} " + " ".join(f"{row[k + '_us']:>9.2f}" for k in fns)
                  + f" {row['floor_us']:>7.2f}", flush=True)
    ln = ln_rows(rows, cols, timer, a.iters, device) if a.layer_norm else []
    fwd = forward_rows(rows, widths, timer, a.iters, device) if a.forward else []
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"device": name, "torch": torch.__version__, "rows": out, "layer_norm": ln, "forward": fwd},
                      fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
