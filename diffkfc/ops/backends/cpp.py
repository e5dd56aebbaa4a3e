"""The ``cpp`` backend: the CPU kernels of ``diffkfc._C`` (``csrc/cpu/``).

They take float32 / float16 / bfloat16 / float64 (half types computed in float32, see
``csrc/cpu/dma.cpp``) and any head size; every op is implemented, forward and backward.
"""
from __future__ import annotations

from .. import extension
from ..checks import FLOATS
from ._compiled import backward, forward

__all__ = ["OPS", "can_run", "forward", "backward"]

OPS = frozenset({"dilated_mask_attention", "dilate_mask", "dct_smoothness"})


def can_run(op: str, inputs) -> tuple[bool, str]:
    if op not in OPS:
        return False, f"cpp does not implement {op}"
    if not extension.loaded():
        return False, extension.reason()
    if inputs.device.type != "cpu":
        return False, f"cpp kernels run on CPU tensors, got {inputs.device.type}"
    if op != "dilate_mask" and inputs.dtype is not None and inputs.dtype not in FLOATS:
        return False, f"cpp {op} takes float32/float16/bfloat16/float64, got {inputs.dtype}"
    return True, ""
