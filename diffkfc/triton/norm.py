"""Fused residual add + LayerNorm for inference (one Triton kernel).

``s, h = add_layer_norm(x, y, norm)`` computes ``s = x + y`` (rounded to ``x``'s dtype, as
the eager sum is) and ``h = norm(s)`` in one pass over the rows: it reads ``x`` and ``y``
once and writes ``s`` and ``h`` once. In the pre-norm decoder every sub-layer ends with
such a pair; eager PyTorch runs them as two kernels, and its LayerNorm kernel moves
bf16 rows of 512 at about a third of the card's bandwidth (measured on an H100,
``benchmarks/RESULTS.md``: 9.3 ms of LayerNorm and 5.2 ms of adds in a 39 ms denoiser
call). ``y=None`` gives the LayerNorm alone.

Statistics in float32 (two-pass mean / variance over the row held in registers), as
``torch.nn.functional.layer_norm`` computes them. No autograd: the model uses this only
where no gradient is needed (:func:`diffkfc.model.layers.fused_norm_enabled`).

This module imports ``triton``.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

__all__ = ["add_layer_norm", "MAX_WIDTH"]

MAX_WIDTH = 16384  # one row per program, held in registers


@triton.jit
def _add_layer_norm_kernel(X, Y, W, B, S, H, stride_x, stride_y, stride_s, stride_h, width, eps,
                           BLOCK: tl.constexpr, HAS_Y: tl.constexpr, HAS_W: tl.constexpr, HAS_B: tl.constexpr,
                           UPCAST: tl.constexpr):
    row = tl.program_id(0).to(tl.int64)
    cols = tl.arange(0, BLOCK)
    mask = cols < width
    x = tl.load(X + row * stride_x + cols, mask=mask, other=0.0)
    if HAS_Y:
        y = tl.load(Y + row * stride_y + cols, mask=mask, other=0.0)
        if UPCAST:  # the interpreter adds bfloat16 raw bits: sum in float32, round to the dtype
            s = (x.to(tl.float32) + y.to(tl.float32)).to(S.dtype.element_ty)
        else:
            s = (x + y).to(S.dtype.element_ty)  # the eager sum's rounding
        tl.store(S + row * stride_s + cols, s, mask=mask)
    else:
        s = x
    v = s.to(tl.float32)
    mean = tl.sum(v, axis=0) / width
    centred = tl.where(mask, v - mean, 0.0)
    var = tl.sum(centred * centred, axis=0) / width
    out = centred * (1.0 / tl.sqrt(var + eps))
    if HAS_W:
        out = out * tl.load(W + cols, mask=mask, other=0.0).to(tl.float32)
    if HAS_B:
        out = out + tl.load(B + cols, mask=mask, other=0.0).to(tl.float32)
    tl.store(H + row * stride_h + cols, out.to(H.dtype.element_ty), mask=mask)


def _rows(t: torch.Tensor) -> torch.Tensor:
    """``t`` as ``[rows, width]`` with unit stride along the width (a view where it can be)."""
    if t.stride(-1) != 1:
        t = t.contiguous()
    try:
        return t.view(-1, t.shape[-1])
    except RuntimeError:
        return t.reshape(-1, t.shape[-1])


def add_layer_norm(x: torch.Tensor, y: torch.Tensor | None, norm: torch.nn.LayerNorm
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x + y, norm(x + y))`` (``y=None``: ``(x, norm(x))``) over the last dim, one kernel.

    ``x`` and ``y`` share shape and dtype (float32, float16, bfloat16); ``norm`` is a
    ``LayerNorm`` over the last dim (its weight and bias in any float dtype). Outputs are
    contiguous, in ``x``'s dtype.
    """
    width = x.shape[-1]
    if tuple(norm.normalized_shape) != (width,):
        raise ValueError(f"add_layer_norm: norm is over {tuple(norm.normalized_shape)}, x's last dim is {width}")
    if y is not None and (y.shape != x.shape or y.dtype != x.dtype or y.device != x.device):
        raise ValueError(f"add_layer_norm: y must match x ({x.dtype} {tuple(x.shape)} on {x.device}), got "
                         f"{y.dtype} {tuple(y.shape)} on {y.device}")
    if x.dtype not in (torch.float32, torch.float16, torch.bfloat16):
        raise ValueError(f"add_layer_norm: x must be float32, float16 or bfloat16, got {x.dtype}")
    if width > MAX_WIDTH:
        raise ValueError(f"add_layer_norm: the last dim must be <= {MAX_WIDTH}, got {width}")
    x2 = _rows(x)
    y2 = _rows(y) if y is not None else x2
    rows = x2.shape[0]
    s = torch.empty_like(x2) if y is not None else x2
    h = torch.empty((rows, width), dtype=x.dtype, device=x.device)
    w, b = norm.weight, norm.bias
    block = triton.next_power_of_2(width)
    if rows:
        _add_layer_norm_kernel[(rows,)](
            x2, y2, w if w is not None else x2, b if b is not None else x2, s, h,
            x2.stride(0), y2.stride(0), s.stride(0), h.stride(0), width, float(norm.eps),
            BLOCK=block, HAS_Y=y is not None, HAS_W=w is not None, HAS_B=b is not None,
            UPCAST=x.device.type == "cpu", num_warps=4 if block <= 1024 else 8,
        )
    shape = x.shape
    return (s.view(shape) if y is not None else x), h.view(shape)
