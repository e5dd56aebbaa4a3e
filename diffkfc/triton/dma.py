"""Triton dilated mask attention (SPEC §2.1): custom ops, block sizes, autograd.

Two operators, both made with ``torch.library.triton_op`` + ``wrap_triton`` (so that
``torch.compile`` sees the kernels and ``torch.library.opcheck`` works):

* ``diffkfc::dma_triton_forward(q, k, v, valid, window, scale) -> (out, lse2)``
* ``diffkfc::dma_triton_backward(grad_out, q, k, v, valid, out, lse2, window, scale) -> (dq, dk, dv)``

``lse2`` is the base-2 log-sum-exp of each query's scaled scores (natural lse · log2 e),
``[B, H, N]`` float32 (float64 for float64 inputs), ``-inf`` for a query with no allowed
key. On a torch without ``triton_op`` (< 2.6), and under ``TRITON_INTERPRET=1``, the same
bodies are wrapped with ``torch.library.custom_op`` (launching the kernels directly) and a
shape-only ``register_fake``.

Kernels are in :mod:`diffkfc.triton._kernels`. Inputs keep their strides (any strides,
stride 0 included, e.g. an expanded ``grad_out``); outputs are contiguous. Head size
``Dh <= 256``; tiles are padded to a power of two ``>= 16`` with masked loads. float32
products run on tensor cores as 3xTF32 (about float32 accuracy) unless TF32 is allowed
(see :func:`_precision`). float64 runs on small tiles (meant for ``gradcheck``).

This module imports ``triton``; an ``ImportError`` here is reported by
:mod:`diffkfc.ops` as the reason the triton backend is unavailable.
"""
from __future__ import annotations

import contextlib
import math
import os
import struct
from typing import NamedTuple

import torch
import triton

from . import _kernels as _k

__all__ = ["dilated_mask_attention", "supports", "tile_override", "MAX_HEAD_DIM", "DTYPES"]

MAX_HEAD_DIM = 256
_LOG2E = 1.0 / math.log(2.0)
DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)


def supports(q: torch.Tensor) -> tuple[bool, str]:
    """Whether these kernels take ``q``'s dtype and head size (the backend's ``can_run``)."""
    if q.dtype not in DTYPES:
        return False, f"triton dilated_mask_attention takes float32/float16/bfloat16/float64, got {q.dtype}"
    if q.shape[-1] > MAX_HEAD_DIM:
        return False, f"triton dilated_mask_attention takes head size <= {MAX_HEAD_DIM}, got {q.shape[-1]}"
    return True, ""


# ----------------------------------------------------------------------------- block sizes


class _Blocks(NamedTuple):
    block_m: int  # queries per tile
    block_n: int  # keys per tile
    num_warps: int
    num_stages: int


_KINDS = ("fwd", "dq", "dkdv")
_OVERRIDE: dict[str, _Blocks] = {}


@contextlib.contextmanager
def tile_override(**blocks):
    """Use these tiles instead of :func:`_blocks`' for the kernels named (``fwd``, ``dq``,
    ``dkdv``; each a ``(block_m, block_n, num_warps, num_stages)`` tuple) inside the block:
    how ``benchmarks/tune_triton.py`` measures candidate tiles. Not thread-safe; a function
    already traced by ``torch.compile`` keeps the tiles it was traced with."""
    bad = sorted(set(blocks) - set(_KINDS))
    if bad:
        raise ValueError(f"tile_override: kinds must be among {_KINDS}, got {bad}")
    new = {}
    for kind, value in blocks.items():
        cfg = _Blocks(*(int(x) for x in value))
        if (min(cfg.block_m, cfg.block_n) < 16 or any(x & (x - 1) for x in (cfg.block_m, cfg.block_n, cfg.num_warps))
                or cfg.num_stages < 1):
            raise ValueError(f"tile_override: {kind} needs power-of-two tiles >= 16 and warps, stages >= 1, got {cfg}")
        new[kind] = cfg
    old = dict(_OVERRIDE)
    _OVERRIDE.update(new)
    try:
        yield
    finally:
        _OVERRIDE.clear()
        _OVERRIDE.update(old)


def _interpreting(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" or os.environ.get("TRITON_INTERPRET", "0") == "1"


# Key tiles (``block_n`` of the forward and dq kernels) of at least this many keys when the
# kernels draw attention dropout: on an H200 (2026-12-24) the 16 x 16 tiles of Dh 148 drew wrong
# keep masks (about 30 % kept at p = 0.3) and the float32 Dh 128 cases (16-key tiles) failed
# too (a run cut off before its report); every passing case had 32- or 64-key tiles, the
# dk / dv kernel's 16-query tiles included. Not yet run on a GPU with this clamp.
DROPOUT_MIN_KEY_TILE = 32


def _blocks(kind: str, q: torch.Tensor, block_d: int, window: int, dropout: bool = False) -> _Blocks:
    """:func:`_tiles`, with key tiles of at least :data:`DROPOUT_MIN_KEY_TILE` keys in the
    forward and dq kernels when they draw attention dropout."""
    cfg = _tiles(kind, q, block_d, window)
    if dropout and kind in ("fwd", "dq") and cfg.block_n < DROPOUT_MIN_KEY_TILE:
        cfg = cfg._replace(block_n=DROPOUT_MIN_KEY_TILE)
    return cfg


def _tiles(kind: str, q: torch.Tensor, block_d: int, window: int) -> _Blocks:
    """Tile sizes per kernel (``fwd``, ``dq``, ``dkdv``), head size, dtype and window.

    Starting points for H100/H200 (they compile for sm_90 to HGMMA without register
    spills, float32 with Dh > 64 aside: 3xTF32 needs many registers), to be tuned with ``benchmarks/bench_ops.py``. For
    ``dkdv``, ``block_n`` keys own the accumulators and ``block_m`` queries stream. A narrow
    band (``2·window + 1 <= 32``) gets short streaming tiles: fewer products outside the
    band. The interpreter (CPU) gets 16×16 tiles, as it runs a program per tile in NumPy;
    float64 (meant for gradcheck) too. :func:`tile_override` replaces the result.
    """
    if kind in _OVERRIDE:
        return _OVERRIDE[kind]
    if _interpreting(q) or q.dtype == torch.float64:
        return _Blocks(16, 16, 4, 1)
    small = 2 * window + 1 <= 32
    wide = block_d > 64
    if block_d > 128:  # Dh in (128, 256]: correctness first
        return _Blocks(64, 32, 8, 1) if kind == "fwd" and q.element_size() == 2 else _Blocks(16, 16, 4, 1)
    if q.dtype == torch.float32:  # 3xTF32 / TF32 tensor cores, 4-byte tiles (Dh > 64 spills a little)
        if kind == "fwd":
            return _Blocks(64, 16, 4, 1) if wide else _Blocks(64, 16 if small else 32, 4, 2)
        if kind == "dq":
            return _Blocks(32, 16, 4, 2) if wide else _Blocks(64, 16 if small else 32, 4, 2)
        return _Blocks(16, 32, 4, 2) if wide else _Blocks(16, 64, 4, 2)
    # float16 / bfloat16
    if kind == "fwd":
        if small:
            return _Blocks(64, 32, 4, 2 if wide else 3)
        if not wide and q.shape[2] <= 256:  # the model's lengths: benchmarks/tune_triton.py on an H100
            # 128-row tiles with the key bias loaded ahead (see _ahead): B 128 H 8 N 196 Dh 64, global window,
            # 0.068 ms against 0.075 for (64, 32, 4, 3) and Flash's 0.059 (2026-12-23); kept for many heads
            # only, as half the programs of 64-row tiles may leave SMs idle at small batches (not measured)
            if q.shape[0] * q.shape[1] >= 512:
                return _Blocks(128, 32, 4, 3)
            return _Blocks(64, 32, 4, 3)
        return _Blocks(128, 64, 8 if wide else 4, 2 if wide else 3)
    if kind == "dq":
        return _Blocks(64, 16 if small else 32, 8 if wide else 4, 2)
    return _Blocks(16 if small else 32, 64, 8 if wide else 4, 2)


def _precision(dtype: torch.dtype) -> str | None:
    """``tl.dot`` input precision for float32: 3xTF32 (about float32 accuracy, on tensor
    cores) unless torch allows TF32 (``torch.backends.cuda.matmul.allow_tf32``, set by
    ``torch.set_float32_matmul_precision("high")``); ``DIFFKFC_TRITON_FP32_DOT=ieee|tf32x3|tf32``
    forces one (``ieee`` runs on the FMA units, slowly)."""
    if dtype != torch.float32:
        return None
    forced = os.environ.get("DIFFKFC_TRITON_FP32_DOT")
    if forced:
        if forced not in ("ieee", "tf32x3", "tf32"):
            raise ValueError(f"DIFFKFC_TRITON_FP32_DOT must be ieee, tf32x3 or tf32, got {forced!r}")
        return forced
    return "tf32" if torch.backends.cuda.matmul.allow_tf32 else "tf32x3"


def _ahead(kind: str, cfg: _Blocks) -> bool:
    """Whether a kernel loads each key tile's bias one loop iteration ahead (``AHEAD`` in
    :mod:`diffkfc.triton._kernels`): the forward on 128-row tiles only. On an H100
    (2026-12-23, B 128 H 8 N 196 Dh 64 bf16, global window) it took the (128, 32, 4, 3)
    forward from 0.0773–0.0779 to 0.0679–0.0681 ms, but slowed the (64, 32, 4, 3) forward
    (0.0777–0.0785 against 0.0751–0.0754) and the dq kernel (0.243 against 0.238 ms for the
    whole backward). ``DIFFKFC_TRITON_AHEAD=0`` / ``1`` forces it off / on (to measure it)."""
    setting = os.environ.get("DIFFKFC_TRITON_AHEAD", "")
    if setting not in ("", "0", "1"):
        raise ValueError(f"DIFFKFC_TRITON_AHEAD must be 0 or 1, got {setting!r}")
    if setting:
        return setting == "1"
    return kind == "fwd" and cfg.block_m >= 128


def _upcast(q: torch.Tensor) -> bool:
    """Whether ``tl.dot`` must get float32 operands: bfloat16 under the interpreter."""
    return q.dtype == torch.bfloat16 and _interpreting(q)


def _split(x: float) -> tuple[float, float]:
    """``x = hi + lo`` with both parts representable in float32 (Triton's float arguments)."""
    hi = _to_f32(x)
    return hi, _to_f32(x - hi)


def _to_f32(x: float) -> float:
    # plain Python (no tensor), so the op bodies stay traceable under FakeTensorMode
    return struct.unpack("f", struct.pack("f", x))[0]


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _block_d(dh) -> int:
    """Head size padded to a power of two >= 16 (a loop, so a SymInt ``dh`` only adds guards)."""
    p = 16
    while p < dh:
        p *= 2
    return p


def _device(t: torch.Tensor):
    """Launch on the tensors' GPU when it is not the current one (no-op otherwise, so the
    op bodies stay simple to trace)."""
    if t.device.type == "cuda" and t.device.index is not None and t.device.index != torch.cuda.current_device():
        return torch.cuda.device(t.device)
    return contextlib.nullcontext()


def _strides(t: torch.Tensor) -> tuple[int, int, int, int]:
    return tuple(t.stride())  # type: ignore[return-value]


# ----------------------------------------------------------------------------- op bodies
#
# ``launch=False`` gives the outputs' shapes only (the fake kernel of the custom_op path).
# ``wrap_triton`` is torch's on the triton_op path and the identity on the custom_op path.

_TRACEABLE = isinstance(_k._dma_fwd_kernel, triton.runtime.jit.JITFunction)  # False under the interpreter
_HAS_TRITON_OP = hasattr(torch.library, "triton_op") and hasattr(torch.library, "wrap_triton")  # torch >= 2.6
_USE_TRITON_OP = _HAS_TRITON_OP and _TRACEABLE

if _USE_TRITON_OP:
    from torch.library import wrap_triton
else:

    def wrap_triton(kernel):
        return kernel


def _mask_bytes(valid: torch.Tensor) -> torch.Tensor:
    """``valid`` ``[B, N]`` as contiguous int8 bytes: eager, a view of a contiguous bool mask
    (no copy, no kernel launch); else, and when traced (where Inductor folds the conversion
    into its graph), a conversion."""
    # traced (torch.compile, and the fake / functional tensors of its op tracing, where
    # is_compiling() is False): Inductor cannot lower a bool -> int8 view (torch 2.11)
    traced = type(valid) is not torch.Tensor or torch.compiler.is_compiling()
    if valid.dtype == torch.bool and valid.is_contiguous() and not traced:
        return valid.view(torch.int8)
    return valid.to(torch.int8).contiguous()


def dropout_draws() -> int:
    """Keys decided by one Philox call of the attention dropout (``_kernels._keep``): 8
    (16-bit numbers, the default) or 4 (float32 uniforms); ``DIFFKFC_TRITON_DROPOUT_DRAWS``
    picks. Eight were faster at every training length (H200, 2026-12-24, B 64 H 8 Dh 64 bf16,
    forward + backward: 0.195 against 0.218 ms at 160 tokens; ``benchmarks/RESULTS.md``).
    Forward and backward read it at each call (a compiled graph at its tracing), so set it
    before training starts, not between a forward and its backward."""
    setting = os.environ.get("DIFFKFC_TRITON_DROPOUT_DRAWS", "8")
    if setting not in ("4", "8"):
        raise ValueError(f"DIFFKFC_TRITON_DROPOUT_DRAWS must be 4 or 8, got {setting!r}")
    return int(setting)


def effective_dropout(dropout_p: float, draws: int | None = None) -> float:
    """The drop probability the kernels apply for ``dropout_p``: ``dropout_p`` itself with
    float uniforms, ``round(dropout_p · 2¹⁶) / 2¹⁶`` with 16-bit numbers (``draws == 8``; at
    most 2⁻¹⁷ away). The kept probabilities are scaled by ``1 / (1 - effective_dropout)``,
    so the expectation is exact either way."""
    if (dropout_draws() if draws is None else draws) == 8:
        return min(round(dropout_p * 65536), 65535) / 65536
    return dropout_p


def _dropout_args(dropout_p: float, seed: torch.Tensor | None) -> tuple:
    """``SEED, DROP_P, INV_KEEP`` and the ``DRAWS`` of a launch (the mask bytes stand in for
    an unused seed)."""
    if dropout_p <= 0.0:
        return None, 0.0, 1.0, 4
    draws = dropout_draws()
    p = effective_dropout(dropout_p, draws)
    threshold = round(p * 65536) if draws == 8 else _to_f32(p)
    return seed, threshold, _to_f32(1.0 / (1.0 - p)), draws


def _span(n: int, nk: int) -> int:
    """The widest ``|i - j|`` of ``n`` queries against ``nk`` keys: a window at least this
    wide is global (no band test)."""
    return max(n, nk, 1) - 1


def _forward_body(q, k, v, valid, window: int, scale: float, launch: bool = True, dropout_p: float = 0.0,
                  seed: torch.Tensor | None = None):
    """``(out, lse2)`` of ``n = q.shape[2]`` queries against ``nk = k.shape[2]`` keys (the
    dilated mask attention has ``nk == n``); ``dropout_p > 0`` drops probabilities with the
    Philox stream of ``seed`` (an int64 ``[1]`` device tensor), as :mod:`.attention` does."""
    b, h, n, dh = q.shape
    nk = k.shape[2]
    out = torch.empty((b, h, n, dh), dtype=q.dtype, device=q.device)
    lse = torch.empty((b, h, n), dtype=_acc_dtype(q.dtype), device=q.device)
    if not launch or out.numel() == 0:
        return out, lse
    span = _span(n, nk)
    window = min(window, span)  # a wider window is global (ops.GLOBAL_SPAN under compile)
    block_d = _block_d(dh)
    cfg = _blocks("fwd", q, block_d, window, dropout=dropout_p > 0.0)
    qk_hi, qk_lo = _split(scale * _LOG2E)
    grid = (triton.cdiv(n, cfg.block_m) * b * h,)
    valid8 = _mask_bytes(valid)
    seed, drop_p, inv_keep, draws = _dropout_args(dropout_p, seed)
    with _device(q):
        wrap_triton(_k._dma_fwd_kernel)[grid](
            q, k, v, valid8, out, lse,
            *_strides(q), *_strides(k), *_strides(v), *_strides(out),
            h, n, nk, dh, window, qk_hi, qk_lo, valid8 if seed is None else seed, drop_p, inv_keep,
            BLOCK_M=cfg.block_m, BLOCK_N=cfg.block_n, BLOCK_D=block_d,
            F64=q.dtype == torch.float64, PREC=_precision(q.dtype), UPCAST=_upcast(q), BAND=window < span,
            AHEAD=_ahead("fwd", cfg), DROPOUT=seed is not None, DRAWS=draws, num_warps=cfg.num_warps,
            num_stages=cfg.num_stages,
        )
    return out, lse


def _backward_body(grad_out, q, k, v, valid, out, lse, window: int, scale: float, launch: bool = True,
                   dropout_p: float = 0.0, seed: torch.Tensor | None = None):
    b, h, n, dh = q.shape
    nk = k.shape[2]
    dq = torch.empty((b, h, n, dh), dtype=q.dtype, device=q.device)
    dk = torch.empty((b, h, nk, dh), dtype=k.dtype, device=q.device)
    dv = torch.empty((b, h, nk, dh), dtype=v.dtype, device=q.device)
    if not launch or dq.numel() == 0 or dk.numel() == 0:
        if launch:  # no queries or no keys: no gradient flows
            for t in (dq, dk, dv):
                t.zero_()
        return dq, dk, dv
    span = _span(n, nk)
    window = min(window, span)  # as in _forward_body
    block_d = _block_d(dh)
    f64, prec, upcast = q.dtype == torch.float64, _precision(q.dtype), _upcast(q)
    valid8 = _mask_bytes(valid)
    s_hi, s_lo = _split(scale)
    qk_hi, qk_lo = _split(scale * _LOG2E)
    delta = torch.empty((b, h, n), dtype=lse.dtype, device=q.device)
    seed, drop_p, inv_keep, draws = _dropout_args(dropout_p, seed)
    drop = dict(DROPOUT=seed is not None, DRAWS=draws)
    seed = valid8 if seed is None else seed

    with _device(q):
        pre_m = 16 if _interpreting(q) or block_d > 128 else 32  # rows per program
        wrap_triton(_k._dma_bwd_preprocess_kernel)[(triton.cdiv(n, pre_m) * b * h,)](
            out, grad_out, delta, *_strides(out), *_strides(grad_out), h, n, dh,
            BLOCK_M=pre_m, BLOCK_D=block_d, num_warps=4, num_stages=1,
        )
        cfg = _blocks("dq", q, block_d, window, dropout=dropout_p > 0.0)
        wrap_triton(_k._dma_bwd_dq_kernel)[(triton.cdiv(n, cfg.block_m) * b * h,)](
            q, k, v, valid8, grad_out, lse, delta, dq,
            *_strides(q), *_strides(k), *_strides(v), *_strides(grad_out), *_strides(dq),
            h, n, nk, dh, window, s_hi, s_lo, qk_hi, qk_lo, seed, drop_p, inv_keep,
            BLOCK_M=cfg.block_m, BLOCK_N=cfg.block_n, BLOCK_D=block_d, F64=f64, PREC=prec, UPCAST=upcast,
            BAND=window < span, AHEAD=_ahead("dq", cfg), **drop, num_warps=cfg.num_warps, num_stages=cfg.num_stages,
        )
        cfg = _blocks("dkdv", q, block_d, window)
        wrap_triton(_k._dma_bwd_dkdv_kernel)[(triton.cdiv(nk, cfg.block_n) * b * h,)](
            q, k, v, valid8, grad_out, lse, delta, dk, dv,
            *_strides(q), *_strides(k), *_strides(v), *_strides(grad_out), *_strides(dk), *_strides(dv),
            h, n, nk, dh, window, s_hi, s_lo, qk_hi, qk_lo, seed, drop_p, inv_keep,
            BLOCK_M=cfg.block_m, BLOCK_N=cfg.block_n, BLOCK_D=block_d, F64=f64, PREC=prec, UPCAST=upcast,
            BAND=window < span, **drop, num_warps=cfg.num_warps, num_stages=cfg.num_stages,
        )
    return dq, dk, dv


# ----------------------------------------------------------------------------- registration
#
# triton_op where it exists and the kernels are compiled: torch.compile then traces into the
# bodies and sees the kernels. Otherwise (torch < 2.6, or TRITON_INTERPRET=1, whose kernels
# run eagerly in NumPy and cannot be traced with fake tensors) an opaque custom_op with a
# shape-only fake kernel; opcheck and torch.compile work on both paths.

_FORWARD = "diffkfc::dma_triton_forward"
_BACKWARD = "diffkfc::dma_triton_backward"
_Tensor = torch.Tensor


def _dma_triton_forward(
    q: _Tensor, k: _Tensor, v: _Tensor, valid: _Tensor, window: int, scale: float
) -> tuple[_Tensor, _Tensor]:
    return _forward_body(q, k, v, valid, window, scale)


def _dma_triton_backward(
    grad_out: _Tensor, q: _Tensor, k: _Tensor, v: _Tensor, valid: _Tensor, out: _Tensor, lse: _Tensor,
    window: int, scale: float,
) -> tuple[_Tensor, _Tensor, _Tensor]:
    return _backward_body(grad_out, q, k, v, valid, out, lse, window, scale)


def define_ops(forward_name: str, forward, backward_name: str, backward):
    """The forward and backward operators of two op bodies: ``torch.library.triton_op`` where
    it exists and the kernels are compiled, else ``custom_op`` (then the caller registers
    shape-only fakes)."""
    make = torch.library.triton_op if _USE_TRITON_OP else torch.library.custom_op
    return make(forward_name, forward, mutates_args=()), make(backward_name, backward, mutates_args=())


_forward_op, _backward_op = define_ops(_FORWARD, _dma_triton_forward, _BACKWARD, _dma_triton_backward)
if not _USE_TRITON_OP:

    @_forward_op.register_fake
    def _(q, k, v, valid, window, scale):
        return _forward_body(q, k, v, valid, window, scale, launch=False)

    @_backward_op.register_fake
    def _(grad_out, q, k, v, valid, out, lse, window, scale):
        return _backward_body(grad_out, q, k, v, valid, out, lse, window, scale, launch=False)


def _setup_context(ctx, inputs, output):
    q, k, v, valid, window, scale = inputs
    out, lse = output
    ctx.save_for_backward(q, k, v, valid, out, lse)
    ctx.window, ctx.scale = window, scale


def _backward(ctx, grad_out, grad_lse):
    q, k, v, valid, out, lse = ctx.saved_tensors
    dq, dk, dv = _backward_op(grad_out, q, k, v, valid, out, lse, ctx.window, ctx.scale)
    return dq, dk, dv, None, None, None


_forward_op.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------- public


def dilated_mask_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int, scale: float
) -> torch.Tensor:
    """Dilated mask attention on the Triton kernels (inputs validated by :mod:`diffkfc.ops`).

    ``window`` is already clamped to ``<= N - 1`` and ``scale`` is a float. Differentiable
    in ``q``, ``k``, ``v``; a query with no allowed key gets 0 and zero gradient.
    """
    ok, why = supports(q)
    if not ok:
        raise ValueError(why)
    out, _ = _forward_op(q, k, v, valid, int(window), float(scale))
    return out
