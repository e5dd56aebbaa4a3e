"""Linear layers whose bias gradient is one ATen column sum (``DIFFKFC_BIAS_GRAD=1``, opt-in).

A training step takes the gradient of each linear layer's bias as a sum of the output's
gradient over every token: ``[B·N, out]`` summed over its rows. Compiled, Inductor writes
those sums as Triton reductions over the outer dimension; at the ``paper`` size (B 64,
~134 tokens: 8,576 rows of 512 columns) an H200 profile shows 32 of them a step at ~12 µs
(``triton_red_fused_sum``), where the 8.8 MB each reads needs ~2 µs at the card's copy rate
(``benchmarks/RESULTS.md``, twenty-eighth session). Measured slower, so opt-in: with
``DIFFKFC_LN_GRAD=1`` too, 16.0 ms a training step against 14.6 on an H200 (2026-12-24);
alone, ATen's sum of 8,576 × 512 bf16 rows took 13.1 µs against Inductor's 4.8 µs.

With the switch, :class:`Linear` computes ``x Wᵀ`` and adds the bias as its own step, whose
backward hands the gradient's column sum to :func:`bias_grad`: an opaque operator (Inductor
calls it as it is) that runs ATen's reduction kernel, accumulating in float32 and writing
the bias's own dtype, so that autocast's cast of the bias gradient back to float32 goes too.
The forward adds the bias after the product is rounded (a rounding more in bf16); the
gradients are the same sums. Evaluation, sampling and anything without autograd keep
``nn.Linear``'s forward; the parameters and checkpoints are ``nn.Linear``'s.
``benchmarks/bench_bias_grad.py`` times the sum alone both ways.

``DIFFKFC_SPLIT_BIAS=1`` (opt-in, measured slower) asks the other question, the forward's:
Inductor lowers a biased linear layer to one ``addmm`` on cuBLAS, and in an H200's GEMM
autotuning (2026-12-24) cuBLAS's ``addmm`` took 48–58 µs for products whose plain ``mm``
took 23–26 µs. With the switch the training forward is ``F.linear(x, W)`` (an ``mm``) plus
the bias cast to its dtype, an add Inductor fuses into the next kernel; the bias gradient
stays autograd's (Inductor's reduction). Timed, the ``mm`` + fused add + GELU costs what
``addmm`` + GELU costs (45.8 against 45.0 µs at 8,576 × 512 → 1,536,
``bench_bias_grad.py --forward``), and the training step is slower with the switch: 16.1 ms
against 14.1 on an H200 (2026-12-24, ``benchmarks/RESULTS.md``, thirtieth session).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..switches import env_switch

__all__ = ["Linear", "bias_grad", "bias_grad_sum", "split_bias"]


def bias_grad_sum() -> bool:
    """Whether training takes the bias gradients from :func:`bias_grad` (``DIFFKFC_BIAS_GRAD``)."""
    return env_switch("DIFFKFC_BIAS_GRAD")


def split_bias() -> bool:
    """Whether training adds each bias after its product, for Inductor to fuse, and leaves the bias
    gradient to autograd (``DIFFKFC_SPLIT_BIAS``)."""
    return env_switch("DIFFKFC_SPLIT_BIAS")


@torch.library.custom_op("diffkfc::bias_grad", mutates_args=())
def bias_grad(grad: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``grad`` ``[..., C]`` summed over every leading dimension, accumulated in float32 (or
    float64 for float64 inputs) and returned as ``dtype`` ``[C]``."""
    if grad.dim() < 1:
        raise ValueError(f"bias_grad: grad must have at least one dimension, got shape {tuple(grad.shape)}")
    return grad.reshape(-1, grad.shape[-1]).sum(0, dtype=dtype)


@bias_grad.register_fake
def _(grad, dtype):
    return grad.new_empty(grad.shape[-1:], dtype=dtype)


class _AddBias(torch.autograd.Function):
    """``y + b`` (``b`` cast to ``y``'s dtype); the backward's bias gradient from :func:`bias_grad`."""

    @staticmethod
    def forward(y, b):
        return y + b.to(y.dtype)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.bias_dtype = inputs[1].dtype

    @staticmethod
    def backward(ctx, grad):
        return grad, bias_grad(grad, ctx.bias_dtype)


class Linear(nn.Linear):
    """``nn.Linear`` whose training forward takes :func:`bias_grad` for the bias gradient
    where ``DIFFKFC_BIAS_GRAD=1``, or adds the bias as a step of its own where
    ``DIFFKFC_SPLIT_BIAS=1`` (the same parameters; elsewhere ``nn.Linear`` itself)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bias is None or not (self.training and torch.is_grad_enabled()):
            return super().forward(x)
        if bias_grad_sum():
            return _AddBias.apply(F.linear(x, self.weight), self.bias)
        if split_bias():  # Inductor: a plain product, the add fused into what follows
            y = F.linear(x, self.weight)
            return y + self.bias.to(y.dtype)
        return super().forward(x)
