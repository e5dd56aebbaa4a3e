"""A / B of the Triton global-window forward: candidate tiles with the key bias loaded one
loop iteration ahead (``DIFFKFC_TRITON_AHEAD=1``) and in its own (``0``), against unmasked
Flash SDPA and the defaults (``dma.dilated_mask_attention``), at issue 16's shape (B 128,
H 8, N 196, Dh 64, bf16, all tokens valid). GPU ms per call from 20 calls recorded as one
CUDA graph (``bench_ops.graph_ms``); two rounds, to show the spread. CUDA only.

    python benchmarks/ab_global_fwd.py
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ops import AttnCase, device_name, graph_ms, make_inputs  # noqa: E402

TILES = [(64, 32, 4, 3), (128, 32, 4, 3), (128, 32, 8, 3), (128, 64, 8, 3)]


def main() -> int:
    if not torch.cuda.is_available():
        print("ab_global_fwd: needs a CUDA device", file=sys.stderr)
        return 2
    from diffkfc.triton import dma as T

    device = torch.device("cuda")
    case = AttnCase(128, 8, 196, -1, 1.0)
    q, k, v, valid = make_inputs(case, torch.bfloat16, device)
    scale = case.dh ** -0.5
    print(f"device: {device_name(device)}, torch {torch.__version__}; {case.name}, bf16, GPU ms per call")
    old = os.environ.get("DIFFKFC_TRITON_AHEAD")
    try:
        for _ in range(2):
            print("flash", round(graph_ms(lambda: F.scaled_dot_product_attention(q, k, v, scale=scale), device), 4))
            os.environ.pop("DIFFKFC_TRITON_AHEAD", None)  # the defaults of dma._blocks / dma._ahead
            ms = graph_ms(lambda: T.dilated_mask_attention(q, k, v, valid, case.n - 1, scale), device)
            print("default", tuple(T._blocks("fwd", q, case.dh, case.n - 1)), round(ms, 4), flush=True)
            for tile in TILES:
                for ahead in "01":
                    os.environ["DIFFKFC_TRITON_AHEAD"] = ahead
                    with T.tile_override(fwd=tile):
                        ms = graph_ms(lambda: T._forward_body(q, k, v, valid, case.n - 1, scale), device)
                    print(tile, "ahead", ahead, round(ms, 4), flush=True)
    finally:
        os.environ.pop("DIFFKFC_TRITON_AHEAD", None)
        if old is not None:
            os.environ["DIFFKFC_TRITON_AHEAD"] = old
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
