"""Gradient-norm clipping, optionally folded into fused Adam (``DIFFKFC_CLIP_IN_ADAM=1``).

:func:`torch.nn.utils.clip_grad_norm_` reads every gradient once for the norm and then
reads and writes it again to scale it (``_foreach_mul_``: 45 M float32 gradients at the
``paper`` size, ~360 MB, ~0.1 ms a step on an H100). Fused Adam (``fused=True``) can divide
each gradient by a ``grad_scale`` tensor as it reads it (the attribute :class:`torch.amp.GradScaler`
sets), so the scale costs no pass of its own: ``grad_scale = max((norm + 1e-6) / max_norm, 1)``
is the inverse of ``clip_grad_norm_``'s clamped coefficient. The update is the same up to
rounding (a division in place of a multiplication); the returned norm is the same total norm.
"""
from __future__ import annotations

import torch

from ..switches import env_switch

__all__ = ["clip_in_adam", "clip_gradients", "total_norm"]


def clip_in_adam() -> bool:
    """``DIFFKFC_CLIP_IN_ADAM``: ``1`` folds the clipping into fused Adam's ``grad_scale``
    where the optimizer is fused; ``0`` (the default) clips with ``clip_grad_norm_``."""
    return env_switch("DIFFKFC_CLIP_IN_ADAM")


def _fused(optimizer: torch.optim.Optimizer) -> bool:
    return isinstance(optimizer, (torch.optim.Adam, torch.optim.AdamW)) and all(
        g.get("fused") for g in optimizer.param_groups)


def total_norm(params: list[torch.Tensor]) -> torch.Tensor:
    """The 2-norm of all of ``params``' gradients together (a 0-d device tensor)."""
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm([p.grad.detach() for p in params])))


def clip_gradients(params: list[torch.Tensor], max_norm: float, optimizer: torch.optim.Optimizer) -> torch.Tensor:
    """Clip the gradients of ``params`` to total norm ``max_norm`` for the next
    ``optimizer.step()`` (``max_norm <= 0``: no clipping); returns the total norm before
    clipping (a 0-d device tensor)."""
    in_adam = max_norm > 0 and clip_in_adam() and _fused(optimizer)
    if not in_adam and getattr(optimizer, "grad_scale", None) is not None:
        optimizer.grad_scale = None  # type: ignore[attr-defined]  # a scale set by an earlier step
    if max_norm <= 0:
        return total_norm(params)
    if not in_adam:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    norm = total_norm(params)
    optimizer.grad_scale = ((norm.float() + 1e-6) / max_norm).clamp(min=1.0)  # type: ignore[attr-defined]
    return norm
