"""Pure-PyTorch definitions of every diffkfc operator (SPEC §2).

This is the path a user would write by hand, and the one the compiled kernels are
checked and benchmarked against: dense masked ``scaled_dot_product_attention`` for the
dilated mask attention, a max-pool for the mask dilation, and batched gather + matmul +
autograd for the DCT smoothness prior. No Python loops over frames.
"""
from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F

__all__ = ["dilated_mask_attention", "dilate_mask", "dct_smoothness", "band_mask", "dct_projections"]


def band_mask(valid: torch.Tensor, window: int) -> torch.Tensor:
    """``[B, 1, N, N]`` bool: query ``i`` may attend key ``j`` iff ``valid[b, j]`` and ``|i-j| <= window``."""
    n = valid.shape[-1]
    pos = torch.arange(n, device=valid.device)
    band = (pos[:, None] - pos[None, :]).abs() <= window
    return band[None, None] & valid[:, None, None, :]


def dilated_mask_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int, scale: float | None = None
) -> torch.Tensor:
    """Dense masked attention; queries with no allowed key output exactly zero.

    Rows without any allowed key are given an all-true mask before the softmax (so the
    attention stays finite) and then zeroed, which also makes their gradient zero.
    """
    mask = band_mask(valid, window)
    has_key = mask.any(-1, keepdim=True)  # [B, 1, N, 1]
    mask = mask | ~has_key
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)
    return out.masked_fill(~has_key, 0.0)


def dilate_mask(valid: torch.Tensor, window: int, pad: torch.Tensor | None = None) -> torch.Tensor:
    """``out[b, i] = any(valid[b, j] for |i - j| <= window) & pad[b, i]``."""
    n = valid.shape[-1]
    w = min(int(window), max(n - 1, 0))
    out = F.max_pool1d(valid[:, None].float(), kernel_size=2 * w + 1, stride=1, padding=w)[:, 0] > 0.5
    if pad is not None:
        out = out & pad
    return out


@lru_cache(maxsize=64)
def _projections_cpu(lmax: int, n_basis: int) -> torch.Tensor:
    out = torch.zeros(lmax + 1, lmax, lmax, dtype=torch.float64)
    for length in range(1, lmax + 1):
        m = min(n_basis, length)
        n = torch.arange(length, dtype=torch.float64)
        kk = torch.arange(m, dtype=torch.float64)
        basis = math.sqrt(2.0 / length) * torch.cos(math.pi * (n[:, None] + 0.5) * kk[None, :] / length)
        basis[:, 0] = math.sqrt(1.0 / length)
        out[length, :length, :length] = basis @ basis.T
    return out


def dct_projections(lmax: int, n_basis: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """``P[L] = D_L D_Lᵀ`` (zero-padded to ``lmax × lmax``) for every window length ``L ≤ lmax``.

    ``D_L`` holds the first ``min(n_basis, L)`` orthonormal DCT-II bases of length ``L``.
    """
    return _projections_cpu(int(lmax), int(n_basis)).to(device=device, dtype=dtype)


def dct_smoothness(
    x: torch.Tensor,
    key_idx: torch.Tensor,
    key_val: torch.Tensor,
    half_window: int,
    n_basis: int,
    lengths: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Transition loss of Eq. 4 per sequence and its gradient (SPEC §2.3).

    Returns ``loss`` ``[B]`` (float32) and ``grad`` (x's shape and dtype), with the
    gradient zeroed on keyframe rows and on padding.
    """
    b, n, d = x.shape
    dev = x.device
    if lengths is None:
        lengths = torch.full((b,), n, dtype=torch.long, device=dev)
    lengths = lengths.to(device=dev, dtype=torch.long)
    key_idx = key_idx.to(device=dev, dtype=torch.long)
    half_window = min(int(half_window), n)  # larger windows are the whole sequence too
    lw = 2 * half_window + 1

    present = key_idx >= 0  # [B, K]
    length_k = lengths[:, None].expand_as(key_idx)
    win = torch.minimum(length_k, torch.full_like(length_k, lw))  # L per keyframe
    start = (key_idx - half_window).clamp(min=0)
    start = torch.minimum(start, (length_k - win).clamp(min=0))
    offs = torch.arange(lw, device=dev)
    frames = start[..., None] + offs  # [B, K, lw]
    inside = offs[None, None, :] < win[..., None]
    frames = torch.where(inside, frames, torch.zeros_like(frames))
    own = (frames == key_idx[..., None]) & inside

    work = torch.float64 if x.dtype == torch.float64 else torch.float32
    # Works inside torch.inference_mode() too (the sampler's loop): autograd runs on
    # fresh, non-inference copies of the inputs.
    with torch.inference_mode(False), torch.enable_grad():
        xg = x.detach().to(work, copy=True).requires_grad_(True)
        key_val = key_val.to(work, copy=True)
        frames, own, inside, win, present = (t.clone() for t in (frames, own, inside, win, present))
        flat = frames + (torch.arange(b, device=dev) * n)[:, None, None]
        gathered = xg.reshape(b * n, d)[flat]  # [B, K, lw, D]
        g = torch.where(own[..., None], key_val[:, :, None, :], gathered)
        g = g * inside[..., None]
        proj = dct_projections(lw, n_basis, dev, work).clone()[win]  # [B, K, lw, lw]
        resid = proj @ g - g
        count = present.sum(1).clamp(min=1).to(work)  # K_b
        per_key = resid.pow(2).sum((-1, -2)) / win.clamp(min=1).to(work)
        per_key = torch.where(present, per_key, torch.zeros_like(per_key))
        loss = per_key.sum(1) / count
        (grad,) = torch.autograd.grad(loss.sum(), xg)

    keep = torch.arange(n, device=dev)[None, :] < lengths[:, None]  # [B, N]
    is_key = torch.zeros(b, n + 1, dtype=torch.bool, device=dev)
    is_key.scatter_(1, torch.where(present, key_idx, torch.full_like(key_idx, n)), True)
    keep = keep & ~is_key[:, :n]
    grad = grad * keep[..., None]
    loss = loss.detach()
    return (loss if work == torch.float64 else loss.float()), grad.to(x.dtype)
