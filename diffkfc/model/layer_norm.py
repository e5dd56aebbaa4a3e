"""LayerNorms whose weight and bias gradients come from ATen's kernel (``DIFFKFC_LN_GRAD=1``, opt-in).

A LayerNorm's backward has two parts: each row's input gradient (a reduction along the
row, which Inductor fuses with the dropout and residual gradients around it) and the weight
and bias gradients, ``Σ dy·x̂`` and ``Σ dy`` over every token (reductions over the outer
dimension). Compiled, Inductor writes the second as a Triton reduction of its own: 23 a
step at ~20 µs at the ``paper`` size on an H100 and an H200, for ~35 MB of float32 rows that
need ~8 µs at the ~4.2 TB/s an H200 copies (``benchmarks/RESULTS.md``, twenty-eighth session).

With the switch, :class:`LayerNorm` runs the same forward (``native_layer_norm``) and writes
the input gradient as plain tensor code for Inductor to fuse, while the weight and bias
gradients go to :func:`affine_grad`, an opaque operator that runs ATen's
``native_layer_norm_backward`` for those two outputs only. Autocast casts its forward as it
casts ``nn.LayerNorm``'s (float32 in and out on CUDA). Evaluation, sampling and anything
without autograd keep ``nn.LayerNorm``'s forward; the parameters and checkpoints are its own.
Measured slower, so opt-in: with ``DIFFKFC_BIAS_GRAD=1`` too, 16.0 ms a training step against 14.6
on an H200 (2026-12-24; ATen's kernels 25 a step at 30–53 µs); ``benchmarks/bench_bias_grad.py
--layer-norm`` times the sums alone.
"""
from __future__ import annotations

import torch
from torch import nn

from ..switches import env_switch

__all__ = ["LayerNorm", "affine_grad", "ln_grad_kernel"]


def ln_grad_kernel() -> bool:
    """Whether training takes the LayerNorm weight and bias gradients from :func:`affine_grad`
    (``DIFFKFC_LN_GRAD``)."""
    return env_switch("DIFFKFC_LN_GRAD")


@torch.library.custom_op("diffkfc::layer_norm_affine_grad", mutates_args=())
def affine_grad(grad: torch.Tensor, x: torch.Tensor, mean: torch.Tensor, rstd: torch.Tensor,
                weight: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Σ grad·x̂, Σ grad)`` over every leading dimension of ``x`` ``[..., C]``, where
    ``x̂ = (x - mean) · rstd`` (``mean`` / ``rstd`` ``[..., 1]``, as ``native_layer_norm``
    returns them): a LayerNorm's weight and bias gradients, in ``weight``'s and ``bias``'s dtypes."""
    c = x.shape[-1]
    if grad.shape != x.shape or weight.shape != (c,) or bias.shape != (c,):
        raise ValueError(f"affine_grad: grad {tuple(grad.shape)} must match x {tuple(x.shape)}, weight and bias "
                         f"must be ({c},), got {tuple(weight.shape)} / {tuple(bias.shape)}")
    _, dw, db = torch.ops.aten.native_layer_norm_backward(grad, x, [c], mean, rstd, weight, bias,
                                                          [False, True, True])
    return dw.to(weight.dtype), db.to(bias.dtype)


@affine_grad.register_fake
def _(grad, x, mean, rstd, weight, bias):
    return torch.empty_like(weight), torch.empty_like(bias)


class _LayerNorm(torch.autograd.Function):
    """``native_layer_norm`` over the last dimension; the input gradient as tensor code, the
    weight and bias gradients from :func:`affine_grad`."""

    @staticmethod
    def forward(x, weight, bias, eps):
        return torch.native_layer_norm(x, [x.shape[-1]], weight, bias, eps)

    @staticmethod
    def setup_context(ctx, inputs, output):
        x, weight, bias, _ = inputs
        _, mean, rstd = output
        ctx.mark_non_differentiable(mean, rstd)
        ctx.save_for_backward(x, weight, bias, mean, rstd)

    @staticmethod
    def backward(ctx, grad, _grad_mean, _grad_rstd):
        x, weight, bias, mean, rstd = ctx.saved_tensors
        xc = x.to(grad.dtype)  # the input as the forward computed it (autocast on CUDA: a bf16 x in float32)
        xhat = (xc - mean) * rstd
        g = grad * weight
        dx = rstd * (g - g.mean(-1, keepdim=True) - xhat * (g * xhat).mean(-1, keepdim=True))
        dw, db = affine_grad(grad, xc, mean, rstd, weight, bias)
        return dx.to(x.dtype), dw, db, None


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` over the last dimension whose training forward takes :func:`affine_grad`
    for the weight and bias gradients where ``DIFFKFC_LN_GRAD=1`` (elsewhere ``nn.LayerNorm``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.weight is None or self.bias is None or len(self.normalized_shape) != 1
                or not (self.training and torch.is_grad_enabled() and ln_grad_kernel())):
            return super().forward(x)
        # autocast casts native_layer_norm inside as it casts nn.LayerNorm's (float32 on CUDA)
        return _LayerNorm.apply(x, self.weight, self.bias, self.eps)[0]
