"""Forward and backward of the ``torch.ops.diffkfc`` kernels, shared by ``cpp`` and ``cuda``.

Both backends call the same ops; the dispatcher picks the CPU or CUDA kernel by the
tensors' device (``csrc/cpu/*.cpp``, ``csrc/cuda/*.cpp``). Their fake kernels and autograd
formulas are registered in :mod:`diffkfc.ops.registration`.
"""
from __future__ import annotations

import torch

from ..checks import is_compiling

_RANGE_ERRORS = ("dct_smoothness: key_idx must lie", "dct_smoothness: lengths must lie")


def forward(op: str, *args):
    """The op's result, as the public function returns it (arguments as in
    :func:`diffkfc.ops.backends.reference.forward`)."""
    if op == "dilated_mask_attention":
        q, k, v, valid, window, scale = args
        # contiguous here, not in the kernel's glue: autograd then saves these copies, and the
        # backward does not copy q, k, v (views of one qkv projection) a second time
        out, _ = torch.ops.diffkfc.dma_forward(q.contiguous(), k.contiguous(), v.contiguous(), valid, int(window),
                                               float(scale))
        return out
    if op == "dilate_mask":
        valid, window, pad = args
        return torch.ops.diffkfc.dilate_mask(valid, int(window), pad)
    if op == "dct_smoothness":
        x, key_idx, key_val, lengths, half_window, n_basis = args
        call = (x, key_idx.to(device=x.device, dtype=torch.long), key_val.to(x.dtype), lengths, int(half_window),
                int(n_basis))
        if is_compiling():
            return torch.ops.diffkfc.dct_smoothness(*call)
        try:
            return torch.ops.diffkfc.dct_smoothness(*call)
        except RuntimeError as exc:  # the op's range checks: the public error type is ValueError
            msg = str(exc).splitlines()[0] if str(exc) else ""
            if msg.startswith(_RANGE_ERRORS):
                raise ValueError(msg) from None
            raise
    raise ValueError(f"no compiled kernel for {op}")


def backward(op: str, *args):
    """``dilated_mask_attention(grad_out, q, k, v, valid, out, lse, window, scale) -> (dq, dk, dv)``;
    ``dct_smoothness(grad_loss, grad) -> grad_x``."""
    if op == "dilated_mask_attention":
        return torch.ops.diffkfc.dma_backward(*args)
    if op == "dct_smoothness":
        grad_loss, grad = args
        return grad_loss.to(grad.dtype)[:, None, None] * grad
    raise ValueError(f"no compiled backward for {op}")
