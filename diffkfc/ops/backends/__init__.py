"""The operator backends, one module each, in the manner of NATTEN.

Each of :mod:`.reference`, :mod:`.cpp`, :mod:`.cuda` and :mod:`.triton` exposes

* ``OPS``: the ops it implements;
* ``can_run(op, inputs) -> (ok, reason)``: whether it runs ``op`` on these inputs, and why
  not (a missing extension, another device, a dtype or head size its kernels do not take);
  ``inputs`` is an :class:`Inputs` description, not the tensors, so that the choice can be
  made once at ``torch.compile`` trace time;
* ``forward(op, *args)`` and ``backward(op, *args)``: the op and its gradient formula.

The chooser (:mod:`diffkfc.ops.choice`) asks them in the order of
:data:`diffkfc.ops.policy.PREFERENCE`.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import torch

from ..policy import PREFERENCE
from . import cpp, cuda, reference, triton

__all__ = ["BACKENDS", "Inputs", "get", "implementing"]

BACKENDS = ("reference", "cpp", "cuda", "triton")
_MODULES: dict[str, ModuleType] = {"reference": reference, "cpp": cpp, "cuda": cuda, "triton": triton}


@dataclass(frozen=True)
class Inputs:
    """What a backend's ``can_run`` looks at: the device and, where known, the dtype and the
    attention head size ``Dh`` (None: not given, e.g. when listing available backends)."""

    device: torch.device
    dtype: torch.dtype | None = None
    head_dim: int | None = None


def get(name: str) -> ModuleType:
    """The module of backend ``name``."""
    try:
        return _MODULES[name]
    except KeyError:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}") from None


def implementing(op: str) -> tuple[str, ...]:
    """Backends implementing ``op``, in the order of preference."""
    found = tuple(name for name in PREFERENCE if op in _MODULES[name].OPS)
    if not found:
        raise ValueError(f"unknown op {op!r}")
    return found
