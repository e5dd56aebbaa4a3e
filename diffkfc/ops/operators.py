"""The public operators (SPEC §2): check the arguments, pick a backend, run it.

One call path for every backend: ``choice`` names the backend, its module's ``forward``
runs the op (:mod:`diffkfc.ops.backends`). The first call of any op gives the extension's
warning, if it has one (:func:`diffkfc.ops.extension.check_use`).
"""
from __future__ import annotations

import torch

from . import checks, choice, extension
from .backends import get

__all__ = ["dilated_mask_attention", "dilate_mask", "dct_smoothness", "GLOBAL_SPAN"]

#: A window at least this wide is global for any length the kernels take (N < 2^30): the
#: window a global block passes, a constant, so that ``torch.compile`` with dynamic lengths
#: does not specialise the graph on N (``window = N - 1`` did).
GLOBAL_SPAN = 1 << 30


def dilated_mask_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int, scale: float | None = None
) -> torch.Tensor:
    """Dilated mask attention (SPEC §2.1, paper Eq. 6–7).

    Args:
        q, k, v: ``[B, H, N, Dh]`` float32 / float16 / bfloat16, or float64 (for gradcheck),
            any strides.
        valid: ``[B, N]`` bool, the valid tokens (keys that may be attended).
        window: int ``>= 0``; query ``i`` attends key ``j`` iff ``valid[b, j]`` and
            ``|i - j| <= window``. ``window >= N - 1`` is global attention.
        scale: score scale, default ``1 / sqrt(Dh)``.

    Returns:
        ``[B, H, N, Dh]`` in q's dtype; a query with no allowed key gets exactly 0 (and zero
        gradient).
    """
    checks.check_dma(q, k, v, valid, window)
    extension.check_use(q.device)
    n = q.shape[2]
    if checks.is_compiling():  # the window stays a constant, the kernels clamp it to N - 1 at run
        window = int(window)  # time: with dynamic shapes min(window, N - 1) would specialise the graph on N
    else:
        window = min(int(window), max(n - 1, 0))
    scale = float(q.shape[-1] ** -0.5 if scale is None else scale)
    name, unmasked = choice.dma_plan(q, k, v, valid, window)
    if unmasked:  # a global window over all-valid tokens is plain attention: Flash SDPA, no mask
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=scale)
    return get(name).forward("dilated_mask_attention", q, k, v, valid, window, scale)


def dilate_mask(valid: torch.Tensor, window: int, pad: torch.Tensor | None = None) -> torch.Tensor:
    """Valid-token dilation (SPEC §2.2): ``any(valid[b, j] for |i - j| <= window) & pad[b, i]``.

    Args:
        valid: ``[B, N]`` bool. window: int ``>= 0``. pad: ``[B, N]`` bool, True on real frames.
    """
    checks.check_dilate(valid, window, pad)
    extension.check_use(valid.device)
    name = choice.choose_backend("dilate_mask", valid.device)
    return get(name).forward("dilate_mask", valid, int(window), pad)


def dct_smoothness(
    x: torch.Tensor,
    key_idx: torch.Tensor,
    key_val: torch.Tensor,
    half_window: int,
    n_basis: int,
    lengths: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DCT transition loss (paper Eq. 4) and its gradient, batched (SPEC §2.3).

    Args:
        x: ``[B, N, D]`` motion (normalised features).
        key_idx: ``[B, K]`` keyframe frame indices, ``-1`` = none.
        key_val: ``[B, K, D]`` keyframe poses.
        half_window: ``l``; windows hold ``2 l + 1`` frames around each keyframe, shifted
            inward to fit ``[0, lengths[b])``.
        n_basis: ``m``, the low-frequency DCT bases kept.
        lengths: ``[B]`` real lengths (default ``N``).

    Returns:
        ``loss`` ``[B]`` float32 (float64 for float64 ``x``) and ``grad = ∂ Σ_b loss[b] / ∂x``
        (x's dtype), zero on keyframe rows and padding. ``loss`` is differentiable in ``x``
        through ``grad``.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"dct_smoothness: x must be a torch.Tensor, got {type(x).__name__}")
    name = choice.choose_backend("dct_smoothness", x.device, dtype=x.dtype)
    # The compiled ops check the value ranges themselves (the CUDA one with a 4-byte read).
    lengths = checks.check_dct(x, key_idx, key_val, half_window, n_basis, lengths, values=name == "reference")
    extension.check_use(x.device)
    return get(name).forward("dct_smoothness", x, key_idx, key_val, lengths, int(half_window), int(n_basis))
