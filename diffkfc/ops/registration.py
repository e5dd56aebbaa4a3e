"""``torch.library`` registration: fake kernels and autograd formulas of the diffkfc ops.

* The compiled ops (``TORCH_LIBRARY(diffkfc, m)`` in ``csrc/ops.cpp``) get their fake
  (shape-only) kernels and autograd formulas here, once the extension has loaded
  (:func:`register_compiled_ops`); the backward calls the backends' ``backward``.
* ``diffkfc::dct_smoothness_reference`` is the reference DCT prior as a custom op, whose
  autograd formula uses the gradient it returns (``loss`` differentiable in ``x``), so that
  ``torch.compile`` and ``opcheck`` see it like the compiled op.
* The Triton ops register themselves in :mod:`diffkfc.triton.dma` (imported lazily).
"""
from __future__ import annotations

from typing import Callable

import torch

from . import reference as definitions
from .backends import _compiled
from .backends import reference as reference_backend

__all__ = ["register_compiled_ops"]

_LIB = "diffkfc::"


def _loss_dtype(x: torch.Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32  # as definitions.dct_smoothness


# ----------------------------------------------------------------------------- reference DCT


@torch.library.custom_op(_LIB + "dct_smoothness_reference", mutates_args=())
def _dct_reference(x: torch.Tensor, key_idx: torch.Tensor, key_val: torch.Tensor, lengths: torch.Tensor,
                   half_window: int, n_basis: int) -> tuple[torch.Tensor, torch.Tensor]:
    return definitions.dct_smoothness(x.detach(), key_idx, key_val, half_window, n_basis, lengths)


@_dct_reference.register_fake
def _(x, key_idx, key_val, lengths, half_window, n_basis):
    return x.new_empty((x.shape[0],), dtype=_loss_dtype(x)), torch.empty_like(x, memory_format=torch.contiguous_format)


def _dct_setup(ctx, inputs, output):
    ctx.mark_non_differentiable(output[1])  # the gradient is a result, not a function of x to differentiate
    ctx.save_for_backward(output[1])


def _dct_reference_backward(ctx, grad_loss, grad_grad):
    (grad,) = ctx.saved_tensors
    return reference_backend.backward("dct_smoothness", grad_loss, grad), None, None, None, None, None


_dct_reference.register_autograd(_dct_reference_backward, setup_context=_dct_setup)


# ----------------------------------------------------------------------------- compiled ops

_registered = False


def register_compiled_ops() -> None:
    """Fake kernels and autograd formulas of the ``torch.ops.diffkfc`` kernels (once)."""
    global _registered
    if _registered:
        return
    _registered = True

    @torch.library.register_fake(_LIB + "dma_forward")
    def _dma_forward_fake(q, k, v, valid, window, scale):
        return torch.empty_like(q, memory_format=torch.contiguous_format), q.new_empty(q.shape[:3], dtype=torch.float32)

    @torch.library.register_fake(_LIB + "dma_backward")
    def _dma_backward_fake(grad_out, q, k, v, valid, out, lse, window, scale):
        mk: Callable = lambda t: torch.empty_like(t, memory_format=torch.contiguous_format)  # noqa: E731
        return mk(q), mk(k), mk(v)

    @torch.library.register_fake(_LIB + "dilate_mask")
    def _dilate_fake(valid, window, pad):
        return torch.empty_like(valid)

    @torch.library.register_fake(_LIB + "dct_smoothness")
    def _dct_fake(x, key_idx, key_val, lengths, half_window, n_basis):
        return x.new_empty((x.shape[0],), dtype=_loss_dtype(x)), torch.empty_like(x, memory_format=torch.contiguous_format)

    def _dma_setup(ctx, inputs, output):
        q, k, v, valid, window, scale = inputs
        out, lse = output
        ctx.mark_non_differentiable(lse)  # the backward formula covers out only
        ctx.save_for_backward(q, k, v, valid, out, lse)
        ctx.window, ctx.scale = window, scale

    def _dma_backward(ctx, grad_out, grad_lse):
        q, k, v, valid, out, lse = ctx.saved_tensors
        dq, dk, dv = _compiled.backward("dilated_mask_attention", grad_out, q, k, v, valid, out, lse, ctx.window,
                                        ctx.scale)
        return dq, dk, dv, None, None, None

    torch.library.register_autograd(_LIB + "dma_forward", _dma_backward, setup_context=_dma_setup)

    def _dct_backward(ctx, grad_loss, grad_grad):
        (grad,) = ctx.saved_tensors
        return _compiled.backward("dct_smoothness", grad_loss, grad), None, None, None, None, None

    torch.library.register_autograd(_LIB + "dct_smoothness", _dct_backward, setup_context=_dct_setup)
