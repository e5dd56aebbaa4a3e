"""Measure candidate tiles of the Triton dilated-mask-attention kernels (CUDA only).

For each case (issue 16's shapes: B 128, H 8, N 196, Dh 64, bf16; the global window over
all-valid tokens and windows 2 / 8 at 5 % valid) and each kernel (``fwd``; ``dq`` and
``dkdv``, timed as the whole backward with the other kernel on its default tiles), every
candidate tile runs with :func:`diffkfc.triton.dma.tile_override`; GPU time per call is
20 calls recorded as one CUDA graph (``bench_ops.graph_ms``). Each candidate's output is
compared with the default tiles' (max abs difference); unmasked Flash SDPA is the
yardstick of the global case. The fastest correct tile per (case, kernel) is printed
last: what ``diffkfc.triton.dma._blocks`` should return there. The forward and dq kernels'
default tile runs once more with ``DIFFKFC_TRITON_AHEAD`` against its default (the key bias
loaded one loop iteration ahead, or in its own).

    python benchmarks/tune_triton.py --json tune.json
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ops import AttnCase, device_name, graph_ms, make_inputs  # noqa: E402

CASES = [AttnCase(128, 8, 196, -1, 1.0), AttnCase(128, 8, 196, 2, 0.05), AttnCase(128, 8, 196, 8, 0.05)]
# (block_m, block_n, num_warps, num_stages)
WIDE = {
    # (64, 256, ...): N <= 256 in one key tile, one softmax pass (2026-12-23: a second launch of 16-row
    # tiles for the partial last query tile measured 0.083 ms against 0.074 in one launch, H100: removed)
    "fwd": [(128, 32, 4, 3), (64, 32, 4, 3), (128, 64, 4, 3), (64, 64, 4, 3), (64, 32, 4, 4), (64, 16, 4, 3),
            (32, 32, 2, 3), (64, 32, 8, 3), (64, 256, 8, 1), (64, 256, 4, 1), (64, 128, 4, 3), (64, 32, 4, 2),
            (64, 32, 2, 3), (64, 16, 2, 3)],
    "dq": [(64, 32, 4, 2), (64, 64, 4, 2), (128, 64, 8, 2), (64, 128, 4, 2), (128, 32, 8, 2), (32, 64, 4, 2),
           (128, 64, 4, 2), (64, 64, 4, 3)],
    "dkdv": [(32, 64, 4, 2), (64, 64, 4, 2), (32, 128, 4, 2), (64, 128, 8, 2), (16, 64, 4, 2), (64, 32, 4, 2),
             (32, 128, 8, 2), (64, 64, 4, 3)],
}
NARROW = {
    "fwd": [(64, 32, 4, 3), (32, 32, 4, 2), (64, 16, 4, 2), (32, 16, 2, 2), (128, 32, 4, 3), (16, 16, 1, 1),
            (32, 32, 2, 2), (64, 32, 2, 2)],
    "dq": [(64, 16, 4, 2), (32, 16, 4, 2), (32, 16, 2, 2), (64, 32, 4, 2), (16, 16, 1, 1), (128, 16, 4, 2)],
    "dkdv": [(16, 64, 4, 2), (16, 32, 2, 2), (16, 32, 4, 2), (32, 64, 4, 2), (16, 16, 1, 1), (16, 128, 4, 2)],
}


@contextlib.contextmanager
def _ahead_flipped(kind: str, tile: tuple):
    """``DIFFKFC_TRITON_AHEAD`` set against the default for this kernel and tile inside the
    block (the key bias loaded one loop iteration ahead or in its own): the A / B."""
    from diffkfc.triton import dma as T

    setting = "0" if T._ahead(kind, T._Blocks(*tile)) else "1"
    old = os.environ.get("DIFFKFC_TRITON_AHEAD")
    os.environ["DIFFKFC_TRITON_AHEAD"] = setting
    try:
        yield
    finally:
        if old is None:
            del os.environ["DIFFKFC_TRITON_AHEAD"]
        else:
            os.environ["DIFFKFC_TRITON_AHEAD"] = old


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float16", "float32"])
    p.add_argument("--json", help="write the rows here")
    a = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("tune_triton: needs a CUDA device", file=sys.stderr)
        return 2
    from diffkfc.triton import dma as T

    device = torch.device("cuda")
    dtype = getattr(torch, a.dtype)
    rows, best = [], []
    print(f"device: {device_name(device)}, torch {torch.__version__}, {a.dtype}")
    for case in CASES:
        q, k, v, valid = make_inputs(case, dtype, device)
        window = case.n - 1 if case.window < 0 else case.window
        scale = case.dh ** -0.5
        go = torch.randn_like(q)
        out, lse = T._forward_body(q, k, v, valid, window, scale)
        ref_fwd = out.float()
        ref_bwd = [t.float() for t in T._backward_body(go, q, k, v, valid, out, lse, window, scale)]
        print(f"\n{case.name}")
        if case.window < 0 and case.density >= 1.0:
            fl = graph_ms(lambda: F.scaled_dot_product_attention(q, k, v, scale=scale), device)
            qg, kg, vg = (t.detach().requires_grad_() for t in (q, k, v))

            def flash_fb():
                F.scaled_dot_product_attention(qg, kg, vg, scale=scale).backward(go)

            fb = graph_ms(flash_fb, device)
            print(f"  flash sdpa (no mask): fwd {fl:.4f} ms, fwd+bwd {fb:.4f} ms")
            rows.append(dict(case=case.name, kernel="flash", tile=None, gpu_ms=fl, fwdbwd_gpu_ms=fb))
        cands = WIDE if 2 * window + 1 > 32 else NARROW
        for kind, tiles in cands.items():
            timed = []
            for tile in tiles:
                try:
                    with T.tile_override(**{kind: tile}):
                        if kind == "fwd":
                            o, _ = T._forward_body(q, k, v, valid, window, scale)
                            err = (o.float() - ref_fwd).abs().max().item()
                            ms = graph_ms(lambda: T._forward_body(q, k, v, valid, window, scale), device)
                        else:
                            g = T._backward_body(go, q, k, v, valid, out, lse, window, scale)
                            err = max((x.float() - r).abs().max().item() for x, r in zip(g, ref_bwd))
                            ms = graph_ms(lambda: T._backward_body(go, q, k, v, valid, out, lse, window, scale),
                                          device)
                except Exception as exc:  # noqa: BLE001 — a tile that does not compile is reported, not fatal
                    print(f"  {kind:5s} {tile}: failed: {type(exc).__name__}: {str(exc)[:120]}")
                    rows.append(dict(case=case.name, kernel=kind, tile=list(tile), error=str(exc)[:300]))
                    continue
                ok = err < (0.05 if dtype != torch.float32 else 1e-3)
                tag = "forward" if kind == "fwd" else "backward"
                print(f"  {kind:5s} {str(tile):18s} {tag} {ms:.4f} ms  max|diff| {err:.2e}{'' if ok else '  WRONG'}")
                rows.append(dict(case=case.name, kernel=kind, tile=list(tile), gpu_ms=ms, max_abs_diff=err, ok=ok))
                if ok and ms is not None:
                    timed.append((ms, tile))
            if kind in ("fwd", "dq"):  # the default tile with the key bias loaded the other way
                with T.tile_override(**{kind: tiles[0]}), _ahead_flipped(kind, tiles[0]):
                    body = ((lambda: T._forward_body(q, k, v, valid, window, scale)) if kind == "fwd" else
                            (lambda: T._backward_body(go, q, k, v, valid, out, lse, window, scale)))
                    ms = graph_ms(body, device)
                    flag = os.environ["DIFFKFC_TRITON_AHEAD"]
                print(f"  {kind:5s} {str(tiles[0]):18s} DIFFKFC_TRITON_AHEAD={flag}: {ms:.4f} ms")
                rows.append(dict(case=case.name, kernel=kind, tile=list(tiles[0]), ahead=flag == "1", gpu_ms=ms))
            if timed:
                ms, tile = min(timed)
                default = [r for r in rows if r["case"] == case.name and r["kernel"] == kind
                           and r.get("tile") == list(tiles[0])]
                d_ms = default[0].get("gpu_ms") if default else None
                best.append(dict(case=case.name, kernel=kind, tile=list(tile), gpu_ms=ms, default_ms=d_ms))
    print("\nbest tile per case and kernel (first candidate = the current default):")
    for b in best:
        gain = f" ({b['default_ms'] / b['gpu_ms']:.2f}x the default)" if b["default_ms"] else ""
        print(f"  {b['case']:38s} {b['kernel']:5s} {str(tuple(b['tile'])):18s} {b['gpu_ms']:.4f} ms{gain}")
    if a.json:
        Path(a.json).write_text(json.dumps(dict(device=device_name(device), torch=torch.__version__,
                                                dtype=a.dtype, rows=rows, best=best), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
