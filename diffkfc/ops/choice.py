"""Which backend runs an op: forced (``DIFFKFC_BACKEND``, :func:`backend`) or chosen.

The automatic choice takes the first backend of :data:`~diffkfc.ops.policy.PREFERENCE`
that implements the op and whose ``can_run`` accepts the inputs (device, dtype, head size),
with the window and density rules of :mod:`diffkfc.ops.policy` for the attention. Every
backend skipped is logged (``logging.getLogger("diffkfc.ops.choice")`` at DEBUG) with its
reason. A forced backend is used for every op it implements (an op it lacks falls back to
the automatic choice); if it implements the op but cannot run on these inputs, a
``RuntimeError`` says why.
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
import os
from typing import Iterator

import torch

from . import policy
from .backends import BACKENDS, Inputs, get, implementing
from .checks import is_compiling

__all__ = ["backend", "forced_backend", "can_run", "available_backends", "choose_backend", "dma_backend"]

log = logging.getLogger(__name__)

_forced: contextvars.ContextVar[str | None] = contextvars.ContextVar("diffkfc_backend", default=None)


def _check_backend_name(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    return name


@contextlib.contextmanager
def backend(name: str) -> Iterator[None]:
    """Force backend ``name`` for the ops called inside the block."""
    token = _forced.set(_check_backend_name(name))
    try:
        yield
    finally:
        _forced.reset(token)


def forced_backend() -> str | None:
    """The forced backend (the innermost :func:`backend` block, else ``DIFFKFC_BACKEND``), or None."""
    name = _forced.get()
    if name is None:
        env = os.environ.get("DIFFKFC_BACKEND")
        if env:
            name = _check_backend_name(env)
    return name


def can_run(name: str, device: torch.device | str, op: str | None = None, *, dtype: torch.dtype | None = None,
            head_dim: int | None = None) -> tuple[bool, str]:
    """Whether backend ``name`` can run ``op`` (default: any op it implements) on tensors of
    ``device`` (with this dtype / attention head size, where given), and why not."""
    module = get(_check_backend_name(name))
    inputs = Inputs(torch.device(device), dtype, head_dim)
    ops = [op] if op is not None else sorted(module.OPS)
    why = ""
    for each in ops:
        ok, why = module.can_run(each, inputs)
        if ok:
            return True, ""
    return False, why


def _constant_result(fn):
    """``torch.compiler.assume_constant_result`` without its import of ``torch._dynamo`` (which
    imports Triton: 1.7 s of ``import diffkfc.ops``). That decorator only sets this attribute
    (``torch/_dynamo/decorators.py``); ``tests/ops/test_choice.py`` checks it still does."""
    fn._dynamo_marked_constant = True
    return fn


def available_backends(device: torch.device | str | None = None) -> list[str]:
    """Backends usable here (for ``device`` if given, else for any device present)."""
    devices = [torch.device(device)] if device is not None else [torch.device("cpu")]
    if device is None and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    return [b for b in BACKENDS if any(can_run(b, d)[0] for d in devices)]


@_constant_result
def choose_backend(op: str, device: torch.device, window: int | None = None, dense: bool = True, *,
                   dtype: torch.dtype | None = None, head_dim: int | None = None, wide: str | None = None) -> str:
    """The backend ``op`` will use on ``device`` (forced one, else the fastest that can run).

    The order is :data:`~diffkfc.ops.policy.PREFERENCE` (cuda → triton → cpp → reference),
    with one exception measured on an H100 (see :mod:`diffkfc.ops.policy`): the ``cuda`` DMA
    kernel visits the keys of a band one by one, so for a wide ``window`` (>
    ``DIFFKFC_CUDA_MAX_WINDOW``) the tensor-core ``triton`` kernel, or else dense SDPA
    (``reference``), is chosen instead — unless ``dense`` is False: few tokens valid, as
    :func:`dma_backend` finds from the inputs. ``dtype`` and ``head_dim`` let each backend
    refuse inputs its kernels do not take. ``wide``: the backend for such a window,
    ``triton`` or ``reference`` (default :func:`~diffkfc.ops.policy.wide_backend` forward
    only; :func:`dma_backend` passes the one for a backward pass to come).

    Under ``torch.compile`` the choice is made once, when the function is traced (the
    ``ContextVar`` holding a forced backend cannot be traced), and baked into the graph.
    """
    implemented = implementing(op)
    inputs = Inputs(torch.device(device), dtype, head_dim)
    forced = forced_backend()
    if forced is not None and forced in implemented:
        ok, why = get(forced).can_run(op, inputs)
        if not ok:
            raise RuntimeError(f"{op}: forced backend {forced!r} cannot run: {why}")
        return forced
    too_wide = dense and window is not None and "cuda" in implemented and window > policy.cuda_max_window()
    wide = policy.wide_backend(False) if wide is None else wide
    for name in implemented:
        if name == "triton" and inputs.device.type == "cpu" and not policy.TRITON_ON_CPU:
            continue  # the Triton interpreter is for tests: used on CPU only when forced
        if too_wide and (name == "cuda" or (name == "triton" and wide == "reference")):
            log.debug("%s: window %d > DIFFKFC_CUDA_MAX_WINDOW over dense tokens: skipping backend %s", op,
                      window, name)
            continue
        ok, why = get(name).can_run(op, inputs)
        if ok:
            return name
        log.debug("%s: skipping backend %s: %s", op, name, why)
    return "reference"


def dma_backend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int) -> str:
    """The backend :func:`~diffkfc.ops.dilated_mask_attention` uses for these inputs (the
    first part of :func:`dma_plan`)."""
    return dma_plan(q, k, v, valid, window)[0]


def dma_plan(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor,
             window: int) -> tuple[str, bool]:
    """``(backend, unmasked)``: how :func:`~diffkfc.ops.dilated_mask_attention` runs these inputs.

    ``unmasked`` is True where the valid count was read (below) and shows a global window
    over tokens that are all valid: that is plain attention, and the op runs unmasked SDPA
    (Flash on a GPU) instead of the backend. Otherwise the backend is
    :func:`choose_backend`'s, refined for a wide window by the inputs: the ``cuda`` kernel
    only visits valid keys (its cost grows with the valid fraction), the tensor-core
    ``triton`` kernel and dense SDPA visit all of them. So a wide window still goes to
    ``cuda`` when at most :func:`~diffkfc.ops.policy.cuda_max_density` of ``valid`` is set
    (0.25 forward only, never when a backward pass follows; the measurements are in
    :mod:`diffkfc.ops.policy`), and otherwise to :func:`~diffkfc.ops.policy.wide_backend`
    (``triton`` forward only, dense SDPA with a backward pass). Reading the fraction costs
    one host sync, so it is read only eager and with a limit strictly between 0 and 1 (the
    forward-only default); a forced backend, ``torch.compile`` and the limits 0 and 1 (0:
    the default with a backward pass, so a training step reads nothing back) skip it.
    """
    dense, unmasked = True, False
    compiling = is_compiling()
    backward = torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad)
    if window > policy.cuda_max_window() and (compiling or (
            forced_backend() is None
            and can_run("cuda", q.device, "dilated_mask_attention", dtype=q.dtype, head_dim=q.shape[-1])[0])):
        limit = policy.cuda_max_density(backward)
        if limit >= 1.0:  # no host read at 1: eager and compiled alike
            dense = False
        elif limit <= 0.0:  # nor at 0 (the default with a backward pass): always the wide-window backend
            dense = True
        elif not compiling:  # (under compile a forward-only wide window stays dense: no host read)
            count = int(valid.count_nonzero())
            dense = count > limit * valid.numel()
            unmasked = count == valid.numel() and window >= q.shape[2] - 1
    # Only "wider than the cuda limit" matters to the choice, and choose_backend, a constant-
    # result function under torch.compile, takes constants only: the global window N - 1 is
    # symbolic under dynamic shapes, and as an argument it broke the graph at every DMA block.
    # The head size likewise (symbolic when an input's last dim is): under compile it is
    # passed as the bucket the backends' limits tell apart (both take 1..256).
    head_dim = q.shape[-1]
    if is_compiling():
        cap = policy.cuda_max_window()
        window = cap + 1 if window > cap else 0
        head_dim = _HEAD_DIM_LIMIT if head_dim <= _HEAD_DIM_LIMIT else _HEAD_DIM_LIMIT + 1
    return choose_backend("dilated_mask_attention", q.device, window, dense, dtype=q.dtype, head_dim=int(head_dim),
                          wide=policy.wide_backend(backward)), unmasked


_HEAD_DIM_LIMIT = 256  # the largest head size of the cuda and triton DMA kernels (backends/cuda.py, triton/dma.py)
