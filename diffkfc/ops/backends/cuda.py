"""The ``cuda`` backend: the CUDA kernels of ``diffkfc._C`` (``csrc/cuda/``).

Present when the extension was built with CUDA (``build_info()["cuda"]``). They take
float32 / float16 / bfloat16 / float64; the attention takes head sizes ``1 <= Dh <=
MAX_HEAD_DIM`` (``kDmaMaxHeadDim`` in ``csrc/cuda/kernels.h``): other inputs fall back.
"""
from __future__ import annotations

from .. import extension
from ..checks import FLOATS
from ._compiled import backward, forward

__all__ = ["OPS", "MAX_HEAD_DIM", "can_run", "forward", "backward"]

OPS = frozenset({"dilated_mask_attention", "dilate_mask", "dct_smoothness"})
MAX_HEAD_DIM = 256  # csrc/cuda/kernels.h: kDmaMaxHeadDim


def can_run(op: str, inputs) -> tuple[bool, str]:
    if op not in OPS:
        return False, f"cuda does not implement {op}"
    if not extension.loaded():
        return False, extension.reason()
    if not extension.has_cuda_kernels():
        return False, "diffkfc._C was built without CUDA kernels"
    if inputs.device.type != "cuda":
        return False, f"cuda kernels run on CUDA tensors, got {inputs.device.type}"
    if op != "dilate_mask" and inputs.dtype is not None and inputs.dtype not in FLOATS:
        return False, f"cuda {op} takes float32/float16/bfloat16/float64, got {inputs.dtype}"
    if op == "dilated_mask_attention" and inputs.head_dim is not None and not 1 <= inputs.head_dim <= MAX_HEAD_DIM:
        return False, f"cuda dilated_mask_attention takes head sizes 1..{MAX_HEAD_DIM}, got {inputs.head_dim}"
    return True, ""
