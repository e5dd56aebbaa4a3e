"""Public operators of diffkfc and the choice of backend (SPEC §2).

Every operator has a pure-PyTorch ``reference`` definition (:mod:`diffkfc.ops.reference`) and
compiled forms: ``cpp`` (CPU kernels of ``diffkfc._C``), ``cuda`` (CUDA kernels of
``diffkfc._C``) and, for the attention, ``triton``. The fastest backend that can run on the
inputs is picked; ``DIFFKFC_BACKEND=reference|cpp|cuda|triton`` or
``with diffkfc.ops.backend(name):`` force one. A missing extension is a reason to skip a
backend, never a crash: everything then runs on ``reference``.

The package, one concern per module:

* :mod:`.operators` — the public functions (checks → choice → backend);
* :mod:`.backends` — one module per backend: ``can_run(op, inputs)``, ``forward``, ``backward``;
* :mod:`.choice` — forcing and the automatic choice; :mod:`.policy` — its thresholds and
  the measurements behind them;
* :mod:`.checks` — argument checks; :mod:`.extension` — loading ``diffkfc._C``, its build
  record and the mismatch warning; :mod:`.registration` — ``torch.library`` fake kernels and
  autograd formulas; :mod:`.reference` — the pure-PyTorch definitions.

Importing this package does not import Triton (seconds); the triton backend imports it on
first need.
"""
from __future__ import annotations

from . import extension as _extension
from . import registration as _registration
from .backends import BACKENDS
from .choice import available_backends, backend, can_run, choose_backend, dma_backend, dma_plan
from .extension import build_info, extension_status
from .operators import GLOBAL_SPAN, dct_smoothness, dilate_mask, dilated_mask_attention

__all__ = [
    "dilated_mask_attention",
    "dilate_mask",
    "dct_smoothness",
    "GLOBAL_SPAN",
    "available_backends",
    "backend",
    "BACKENDS",
    "extension_status",
    "build_info",
    "choose_backend",
    "dma_backend",
    "dma_plan",
    "can_run",
    "op_backends",
]


def op_backends(op: str) -> tuple[str, ...]:
    """Backends implementing ``op``, in the order of preference."""
    from .backends import implementing

    return implementing(op)


# Backends implementing each op (kept for diffkfc.testing and the benchmarks).
_OP_BACKENDS = {op: op_backends(op) for op in ("dilated_mask_attention", "dilate_mask", "dct_smoothness")}

if _extension.loaded():
    _registration.register_compiled_ops()
