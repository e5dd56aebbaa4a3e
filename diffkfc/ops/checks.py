"""Argument checks of the public operators; every message names the op and the argument.

The compiled kernels repeat the shape and dtype checks (``csrc/checks.h``); the checks that
read tensor values back to the host (``dct_smoothness``'s ``lengths`` / ``key_idx`` ranges)
run here only for the reference backend, as the compiled ops make them themselves.
"""
from __future__ import annotations

import contextlib
import contextvars

import torch

__all__ = ["FLOATS", "is_compiling", "trusted_values", "check_window", "check_dma", "check_dilate", "check_dct"]

FLOATS = (torch.float32, torch.float16, torch.bfloat16, torch.float64)


def is_compiling() -> bool:
    return bool(getattr(torch, "compiler", None) and torch.compiler.is_compiling())


_TRUSTED = contextvars.ContextVar("diffkfc_trusted_values", default=False)


@contextlib.contextmanager
def trusted_values():
    """Skip the checks that read tensor values back to the host (index and length ranges)
    inside this block: for a caller that validated its inputs once before a loop whose
    steps must not sync (a graph-captured sampling loop). Shape, dtype and device checks
    still run."""
    token = _TRUSTED.set(True)
    try:
        yield
    finally:
        _TRUSTED.reset(token)


def check_window(op: str, name: str, window) -> None:
    if isinstance(window, bool) or not isinstance(window, int):
        raise TypeError(f"{op}: {name} must be an int, got {type(window).__name__}")
    if window < 0:
        raise ValueError(f"{op}: {name} must be >= 0, got {window}")


def check_dma(q, k, v, valid, window) -> None:
    for name, t in (("q", q), ("k", k), ("v", v), ("valid", valid)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"dilated_mask_attention: {name} must be a torch.Tensor, got {type(t).__name__}")
    if q.dim() != 4:
        raise ValueError(f"dilated_mask_attention: q must be [B, H, N, Dh], got shape {tuple(q.shape)}")
    for name, t in (("k", k), ("v", v)):
        if t.shape != q.shape:
            raise ValueError(
                f"dilated_mask_attention: {name} must have q's shape [B, H, N, Dh] = {tuple(q.shape)}, "
                f"got {tuple(t.shape)}"
            )
        if t.dtype != q.dtype:
            raise TypeError(f"dilated_mask_attention: {name} dtype {t.dtype} != q dtype {q.dtype}")
        if t.device != q.device:
            raise ValueError(f"dilated_mask_attention: {name} is on {t.device}, q on {q.device}")
    if q.dtype not in FLOATS:
        raise TypeError(f"dilated_mask_attention: q must be float32/float16/bfloat16/float64, got {q.dtype}")
    if valid.dtype != torch.bool:
        raise TypeError(f"dilated_mask_attention: valid must be a bool tensor, got {valid.dtype}")
    if valid.dim() != 2 or valid.shape[0] != q.shape[0] or valid.shape[1] != q.shape[2]:
        raise ValueError(
            f"dilated_mask_attention: valid must be [B, N] = [{q.shape[0]}, {q.shape[2]}], got {tuple(valid.shape)}"
        )
    if valid.device != q.device:
        raise ValueError(f"dilated_mask_attention: valid is on {valid.device}, q on {q.device}")
    check_window("dilated_mask_attention", "window", window)


def check_dilate(valid, window, pad) -> None:
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool:
        raise TypeError(f"dilate_mask: valid must be a bool tensor, got {getattr(valid, 'dtype', type(valid))}")
    if valid.dim() != 2:
        raise ValueError(f"dilate_mask: valid must be [B, N], got shape {tuple(valid.shape)}")
    check_window("dilate_mask", "window", window)
    if pad is not None:
        if not isinstance(pad, torch.Tensor) or pad.dtype != torch.bool:
            raise TypeError(f"dilate_mask: pad must be a bool tensor, got {getattr(pad, 'dtype', type(pad))}")
        if pad.shape != valid.shape:
            raise ValueError(f"dilate_mask: pad must have valid's shape {tuple(valid.shape)}, got {tuple(pad.shape)}")


def check_dct(x, key_idx, key_val, half_window, n_basis, lengths, values: bool = True) -> torch.Tensor:
    """Checks of :func:`~diffkfc.ops.dct_smoothness`'s arguments; returns ``lengths`` as a
    ``[B]`` int64 tensor on x's device. ``values`` adds the data-dependent checks
    (``lengths`` / ``key_idx`` ranges), which read the tensors back to the host."""
    for name, t in (("x", x), ("key_idx", key_idx), ("key_val", key_val)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"dct_smoothness: {name} must be a torch.Tensor, got {type(t).__name__}")
    if x.dim() != 3:
        raise ValueError(f"dct_smoothness: x must be [B, N, D], got shape {tuple(x.shape)}")
    if x.dtype not in FLOATS:
        raise TypeError(f"dct_smoothness: x must be a float tensor, got {x.dtype}")
    b, n, d = x.shape
    if key_idx.dim() != 2 or key_idx.shape[0] != b:
        raise ValueError(f"dct_smoothness: key_idx must be [B, K] with B = {b}, got {tuple(key_idx.shape)}")
    if key_idx.dtype.is_floating_point or key_idx.dtype == torch.bool:
        raise TypeError(f"dct_smoothness: key_idx must be an integer tensor, got {key_idx.dtype}")
    if key_val.dim() != 3 or key_val.shape[:2] != key_idx.shape:
        raise ValueError(
            f"dct_smoothness: key_val must be [B, K, D] = [{b}, {key_idx.shape[1]}, {d}], got {tuple(key_val.shape)}"
        )
    if key_val.shape[2] != d:
        raise ValueError(f"dct_smoothness: key_val feature size {key_val.shape[2]} != x's {d}")
    check_window("dct_smoothness", "half_window", half_window)
    check_window("dct_smoothness", "n_basis", n_basis)
    if n_basis < 1:
        raise ValueError(f"dct_smoothness: n_basis must be >= 1, got {n_basis}")
    if lengths is None:
        lengths = torch.full((b,), n, dtype=torch.long, device=x.device)
    else:
        if not isinstance(lengths, torch.Tensor) or lengths.shape != (b,):
            raise ValueError(f"dct_smoothness: lengths must be a [B] = [{b}] tensor")
        lengths = lengths.to(device=x.device, dtype=torch.long)
    if values and not is_compiling() and not _TRUSTED.get():
        if bool(((lengths < 1) | (lengths > n)).any()):
            raise ValueError(f"dct_smoothness: lengths must lie in [1, N={n}], got {lengths.tolist()}")
        bad = (key_idx < -1) | (key_idx >= lengths.to(key_idx.device)[:, None])
        if bool(bad.any()):
            b0, k0 = (int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"dct_smoothness: key_idx must lie in [-1, lengths[b]); key_idx[{b0}, {k0}] = "
                f"{int(key_idx[b0, k0])} with lengths[{b0}] = {int(lengths[b0])}"
            )
    return lengths
