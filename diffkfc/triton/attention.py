"""Key-masked attention with attention dropout on the Triton kernels: the decoder's training
attention (``softmax(q kᵀ · scale + key mask) @ v`` with dropout on the probabilities).

The dilated mask attention's kernels (:mod:`diffkfc.triton._kernels`) with a global window,
``NK`` keys against ``N`` queries (cross-attention: the decoder's ``N + 2`` tokens against the
``N``-frame memory), and dropout drawn in the kernels: one Philox call keyed by (seed +
batch·head, ``i · ceil(NK / D) + j // D``) decides ``D`` consecutive keys ``j`` of query ``i``
(``D`` = 8 16-bit numbers, or 4 float32 uniforms with ``DIFFKFC_TRITON_DROPOUT_DRAWS=4``,
:func:`diffkfc.triton.dma.effective_dropout`: the drop probability ``p`` the numbers can
express); a score is kept when its number is at least ``p`` and scaled by ``1 / (1 - p)``.
The backward kernels draw the same numbers, so no mask is stored.
The seed is an int64 ``[1]`` tensor drawn on the device from torch's generator, so a step
recorded in a CUDA graph draws a new mask at every replay.

Two operators (``torch.library.triton_op`` where it exists, as :mod:`.dma`):

* ``diffkfc::attention_triton_forward(q, k, v, key_valid, scale, dropout_p, seed) -> (out, lse2)``
* ``diffkfc::attention_triton_backward(grad_out, q, k, v, key_valid, out, lse2, scale, dropout_p, seed)
  -> (dq, dk, dv)``

and, where those are ``triton_op``, the same two as opaque ``custom_op`` (``..._opaque``;
:func:`opaque`), whose kernels Inductor does not launch itself.

The same mathematics as ``F.scaled_dot_product_attention(q, k, v, attn_mask=key_valid[:, None,
None, :], dropout_p=dropout_p)``, but with another random stream; a query whose keys are all
masked gets 0 (SDPA gives NaN).
"""
from __future__ import annotations

import os

import torch

from . import dma as _dma

__all__ = ["key_masked_attention", "draw_seed", "MAX_DROPOUT_HEAD_DIM"]

# The largest head size the kernels draw attention dropout for: the sizes that passed on a GPU
# (32 in the tests, the decoder's 64). On an H200 (2026-12-24) float32 Dh 128 drew the forward's
# mask right but its dk was off by 3.3 (both random streams, 150 queries / 148 keys), where
# the interpreter with the GPU's tiles matches the reference: a compiled-kernel fault not
# found, so wider heads keep SDPA with dropout.
MAX_DROPOUT_HEAD_DIM = 64

_FORWARD = "diffkfc::attention_triton_forward"
_BACKWARD = "diffkfc::attention_triton_backward"
_Tensor = torch.Tensor


def _global(q: _Tensor, k: _Tensor) -> int:
    return _dma._span(q.shape[2], k.shape[2])


def _attention_triton_forward(
    q: _Tensor, k: _Tensor, v: _Tensor, key_valid: _Tensor, scale: float, dropout_p: float, seed: _Tensor
) -> tuple[_Tensor, _Tensor]:
    return _dma._forward_body(q, k, v, key_valid, _global(q, k), scale, dropout_p=dropout_p, seed=seed)


def _attention_triton_backward(
    grad_out: _Tensor, q: _Tensor, k: _Tensor, v: _Tensor, key_valid: _Tensor, out: _Tensor, lse: _Tensor,
    scale: float, dropout_p: float, seed: _Tensor,
) -> tuple[_Tensor, _Tensor, _Tensor]:
    return _dma._backward_body(grad_out, q, k, v, key_valid, out, lse, _global(q, k), scale,
                               dropout_p=dropout_p, seed=seed)


def _define(forward_name: str, backward_name: str, opaque: bool):
    """The forward and backward operators, with their fakes (on the ``custom_op`` path) and the
    forward's autograd. ``opaque``: ``custom_op`` whatever torch has, so that Inductor calls
    the op as a whole and Triton's own launcher runs the kernels (as eagerly), instead of
    Inductor launching them from its generated code (``triton_op``)."""
    if opaque:
        forward_op = torch.library.custom_op(forward_name, _attention_triton_forward, mutates_args=())
        backward_op = torch.library.custom_op(backward_name, _attention_triton_backward, mutates_args=())
    else:
        forward_op, backward_op = _dma.define_ops(forward_name, _attention_triton_forward, backward_name,
                                                  _attention_triton_backward)
    if opaque or not _dma._USE_TRITON_OP:

        @forward_op.register_fake
        def _(q, k, v, key_valid, scale, dropout_p, seed):
            return _dma._forward_body(q, k, v, key_valid, _global(q, k), scale, launch=False)

        @backward_op.register_fake
        def _(grad_out, q, k, v, key_valid, out, lse, scale, dropout_p, seed):
            return _dma._backward_body(grad_out, q, k, v, key_valid, out, lse, _global(q, k), scale, launch=False)

    def setup_context(ctx, inputs, output):
        q, k, v, key_valid, scale, dropout_p, seed = inputs
        out, lse = output
        ctx.save_for_backward(q, k, v, key_valid, out, lse, seed)
        ctx.scale, ctx.dropout_p = scale, dropout_p

    def backward(ctx, grad_out, grad_lse):
        q, k, v, key_valid, out, lse, seed = ctx.saved_tensors
        dq, dk, dv = backward_op(grad_out, q, k, v, key_valid, out, lse, ctx.scale, ctx.dropout_p, seed)
        return dq, dk, dv, None, None, None, None

    forward_op.register_autograd(backward, setup_context=setup_context)
    return forward_op, backward_op


_forward_op, _backward_op = _define(_FORWARD, _BACKWARD, opaque=False)
if _dma._USE_TRITON_OP:
    _opaque_forward_op, _ = _define(_FORWARD + "_opaque", _BACKWARD + "_opaque", opaque=True)
else:  # custom_op already
    _opaque_forward_op = _forward_op


def opaque() -> bool:
    """Whether :func:`key_masked_attention` takes the opaque ``custom_op`` pair
    (``DIFFKFC_TRITON_ATTENTION_OPAQUE=1``; default 0: ``triton_op``, traced by Inductor). A
    diagnostic: inside the compiled decoder layers the kernels ran ~25 % slower than alone
    (H200, 2026-12-24); the opaque pair keeps their launch as eager."""
    setting = os.environ.get("DIFFKFC_TRITON_ATTENTION_OPAQUE", "0")
    if setting not in ("0", "1"):
        raise ValueError(f"DIFFKFC_TRITON_ATTENTION_OPAQUE must be 0 or 1, got {setting!r}")
    return setting == "1"


def draw_seed(device: torch.device | str) -> torch.Tensor:
    """An int64 ``[1]`` seed on ``device`` from torch's default generator there (recorded
    CUDA graphs draw a new one at every replay)."""
    return torch.randint(0, 2 ** 40, (1,), device=device, dtype=torch.int64)


def key_masked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_valid: torch.Tensor | None,
                         *, dropout_p: float = 0.0, scale: float | None = None,
                         seed: torch.Tensor | None = None) -> torch.Tensor:
    """``softmax(q kᵀ · scale, keys where key_valid) @ v`` with attention dropout.

    ``q`` ``[B, H, N, Dh]``, ``k`` / ``v`` ``[B, H, NK, Dh]`` (float16, bfloat16 or float32;
    ``Dh <= 256``; with dropout ``Dh <= 128``), ``key_valid`` ``[B, NK]`` bool (True = attend;
    ``None`` = every key).
    ``scale`` defaults to ``Dh ** -0.5``; ``dropout_p`` in ``[0, 1)``; ``seed`` (int64
    ``[1]``, on ``q``'s device) defaults to :func:`draw_seed`. Differentiable in q, k, v.
    """
    if not all(isinstance(t, torch.Tensor) and t.dim() == 4 for t in (q, k, v)):
        raise ValueError("key_masked_attention: q, k and v must be [B, H, N, Dh] tensors, got "
                         f"{[tuple(getattr(t, 'shape', ())) for t in (q, k, v)]}")
    b, h, _, dh = q.shape
    if k.shape != v.shape or k.shape[:2] != (b, h) or k.shape[3] != dh:
        raise ValueError(f"key_masked_attention: k and v must be [B, H, NK, Dh] = [{b}, {h}, NK, {dh}], "
                         f"got k {tuple(k.shape)}, v {tuple(v.shape)}")
    if q.dtype == torch.float64 or not (q.dtype == k.dtype == v.dtype):
        raise ValueError(f"key_masked_attention: q, k, v must share float16 / bfloat16 / float32, "
                         f"got {q.dtype}, {k.dtype}, {v.dtype}")
    ok, why = _dma.supports(q)
    if not ok:
        raise ValueError(why)
    nk = k.shape[2]
    if key_valid is None:
        key_valid = torch.ones(b, nk, dtype=torch.bool, device=q.device)
    elif key_valid.shape != (b, nk) or key_valid.dtype != torch.bool:
        raise ValueError(f"key_masked_attention: key_valid must be a bool [B, NK] = [{b}, {nk}] tensor, "
                         f"got {key_valid.dtype} {tuple(key_valid.shape)}")
    dropout_p = float(dropout_p)
    if not 0.0 <= dropout_p < 1.0:
        raise ValueError(f"key_masked_attention: dropout_p must lie in [0, 1), got {dropout_p}")
    if dropout_p > 0.0 and dh > MAX_DROPOUT_HEAD_DIM:
        # on an H200 (2026-12-24) the 16 x 16 tiles of Dh in (128, 256] drew wrong keep masks
        # (about 30 % kept at p = 0.3), float32 Dh 128 a wrong dk; without dropout they match
        # the reference (tested)
        raise ValueError(f"key_masked_attention: dropout_p > 0 needs a head size Dh <= {MAX_DROPOUT_HEAD_DIM}, "
                         f"got Dh {dh} (use F.scaled_dot_product_attention)")
    if seed is None:
        seed = draw_seed(q.device)
    elif seed.shape != (1,) or seed.dtype != torch.int64 or seed.device != q.device:
        raise ValueError(f"key_masked_attention: seed must be an int64 [1] tensor on {q.device}, "
                         f"got {seed.dtype} {tuple(seed.shape)} on {seed.device}")
    scale = float(dh ** -0.5 if scale is None else scale)
    out, _ = (_opaque_forward_op if opaque() else _forward_op)(q, k, v, key_valid, scale, dropout_p, seed)
    return out
