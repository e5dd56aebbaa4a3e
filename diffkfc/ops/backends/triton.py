"""The ``triton`` backend: the tiled attention kernels of :mod:`diffkfc.triton.dma`.

GPU tensors, or CPU tensors under ``TRITON_INTERPRET=1`` (tests). Triton is imported on the
first question that needs it (a ``can_run`` for a CUDA tensor, or a CPU one under the
interpreter), never by ``import diffkfc.ops``: importing it costs seconds. The kernels take
float32 / float16 / bfloat16 / float64 and head sizes ``Dh <= 256``
(:func:`diffkfc.triton.dma.supports`); other inputs fall back. Forward and backward are the
custom ops ``diffkfc::dma_triton_forward`` / ``dma_triton_backward``, whose autograd
formula is registered in :mod:`diffkfc.triton.dma`.
"""
from __future__ import annotations

import os
import sys
from types import ModuleType

import torch

__all__ = ["OPS", "can_run", "forward", "backward", "import_status", "imported"]

OPS = frozenset({"dilated_mask_attention"})

_kernels: ModuleType | None = None
_reason: str | None = None  # None: not tried yet


def _interpret() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def import_status() -> tuple[bool, str]:
    """Import the kernels (once) and say whether they loaded, and why not."""
    global _kernels, _reason
    if _reason is None:
        try:
            from ...triton import dma
        except Exception as exc:  # triton missing, too old, or broken: a reason, not a crash
            _reason = f"triton kernels unavailable ({type(exc).__name__}: {exc})"
        else:
            _kernels, _reason = dma, ""
    return _kernels is not None, _reason


def imported() -> bool:
    """Whether ``triton`` has been imported in this process (by anyone)."""
    return "triton" in sys.modules


def can_run(op: str, inputs) -> tuple[bool, str]:
    if op not in OPS:
        return False, f"triton does not implement {op}"
    dev = inputs.device.type
    if not (dev == "cuda" or (dev == "cpu" and _interpret())):
        return False, f"triton kernels need CUDA tensors (or TRITON_INTERPRET=1 on CPU), got {dev}"
    ok, why = import_status()
    if not ok:
        return False, why
    if inputs.dtype is not None and inputs.dtype not in _kernels.DTYPES:
        return False, f"triton dilated_mask_attention takes float32/float16/bfloat16/float64, got {inputs.dtype}"
    if inputs.head_dim is not None and inputs.head_dim > _kernels.MAX_HEAD_DIM:
        return False, f"triton dilated_mask_attention takes head sizes <= {_kernels.MAX_HEAD_DIM}, got {inputs.head_dim}"
    return True, ""


def forward(op: str, q, k, v, valid, window: int, scale: float):
    if op != "dilated_mask_attention":
        raise ValueError(f"triton does not implement {op}")
    import_status()
    return _kernels.dilated_mask_attention(q, k, v, valid, window, scale)


def backward(op: str, *args):
    """``dilated_mask_attention(grad_out, q, k, v, valid, out, lse2, window, scale) -> (dq, dk, dv)``
    (``lse2`` is the forward's base-2 log-sum-exp)."""
    if op != "dilated_mask_attention":
        raise ValueError(f"triton does not implement {op}")
    import_status()
    return torch.ops.diffkfc.dma_triton_backward(*args)
