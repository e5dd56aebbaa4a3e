"""The ``reference`` backend: the pure-PyTorch definitions (:mod:`diffkfc.ops.reference`).

Runs anywhere, on every dtype the public ops accept. Its gradients come from autograd (the
attention, through dense SDPA) or, for ``dct_smoothness``, from the gradient the op returns:
the op is the custom op ``diffkfc::dct_smoothness_reference`` (see
:mod:`diffkfc.ops.registration`), whose registered backward is :func:`backward`.
"""
from __future__ import annotations

import torch

from .. import reference as definitions

__all__ = ["OPS", "can_run", "forward", "backward"]

OPS = frozenset({"dilated_mask_attention", "dilate_mask", "dct_smoothness"})


def can_run(op: str, inputs) -> tuple[bool, str]:
    if op not in OPS:
        return False, f"reference does not implement {op}"
    return True, ""


def forward(op: str, *args):
    """``dilated_mask_attention(q, k, v, valid, window, scale)``, ``dilate_mask(valid, window,
    pad)``, ``dct_smoothness(x, key_idx, key_val, lengths, half_window, n_basis)``."""
    if op == "dilated_mask_attention":
        return definitions.dilated_mask_attention(*args)
    if op == "dilate_mask":
        return definitions.dilate_mask(*args)
    if op == "dct_smoothness":
        x, key_idx, key_val, lengths, half_window, n_basis = args
        return torch.ops.diffkfc.dct_smoothness_reference(x, key_idx, key_val, lengths, int(half_window),
                                                          int(n_basis))
    raise ValueError(f"reference does not implement {op}")


def backward(op: str, *args):
    """The gradients, by the definitions' autograd:

    * ``dilated_mask_attention(grad_out, q, k, v, valid, window, scale) -> (dq, dk, dv)``
      (through dense SDPA; the forward is recomputed);
    * ``dct_smoothness(grad_loss, grad) -> ∂ Σ_b grad_loss[b] · loss[b] / ∂x`` from the
      gradient the op returned.
    """
    if op == "dilated_mask_attention":
        grad_out, q, k, v, valid, window, scale = args
        with torch.enable_grad():
            leaves = [t.detach().requires_grad_(True) for t in (q, k, v)]
            out = definitions.dilated_mask_attention(*leaves, valid, window, scale)
            return torch.autograd.grad(out, leaves, grad_out)
    if op == "dct_smoothness":
        grad_loss, grad = args
        return grad_loss.to(grad.dtype)[:, None, None] * grad
    raise ValueError(f"reference does not implement {op}")
