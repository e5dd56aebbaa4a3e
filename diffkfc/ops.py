"""Public operators of diffkfc and the choice of backend (SPEC §2).

Every operator has a pure-PyTorch ``reference`` definition (:mod:`diffkfc.reference`) and
compiled forms: ``cpp`` (CPU kernels of ``diffkfc._C``), ``cuda`` (CUDA kernels of
``diffkfc._C``) and, for the attention, ``triton``. The fastest available backend for the
inputs' device is picked; ``DIFFKFC_BACKEND=reference|cpp|cuda|triton`` or
``with diffkfc.ops.backend(name):`` force one. A forced backend is used for every op it
implements (an op it lacks falls back to the automatic choice); if it implements the op but
cannot run on these inputs, a ``RuntimeError`` says why. A missing extension is a reason
to skip a backend, never a crash: everything then runs on ``reference``.
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
import os
from typing import Callable, Iterator

import torch

from . import reference

__all__ = [
    "dilated_mask_attention",
    "dilate_mask",
    "dct_smoothness",
    "available_backends",
    "backend",
    "BACKENDS",
    "extension_status",
    "choose_backend",
    "dma_backend",
]

log = logging.getLogger(__name__)

BACKENDS = ("reference", "cpp", "cuda", "triton")
# Backends implementing each op, in order of preference for automatic choice.
_OP_BACKENDS = {
    "dilated_mask_attention": ("cuda", "triton", "cpp", "reference"),
    "dilate_mask": ("cuda", "cpp", "reference"),
    "dct_smoothness": ("cuda", "cpp", "reference"),
}

# ----------------------------------------------------------------------------- extension


def _load_extension() -> tuple[bool, bool, str]:
    """Import ``diffkfc._C``; return (loaded, has_cuda, reason-if-not)."""
    if os.environ.get("DIFFKFC_NO_EXT", "0") == "1":
        return False, False, "DIFFKFC_NO_EXT=1"
    try:
        from . import _C  # noqa: F401
    except (ImportError, OSError) as exc:  # not built, or built against another torch
        return False, False, (
            f"extension diffkfc._C not importable ({exc}); build it with "
            "`pip install --no-build-isolation -e .`"
        )
    info = dict(kv.split("=", 1) for kv in torch.ops.diffkfc.build_info().split(";"))
    built, running = info.get("torch", "?").split("+")[0], torch.__version__.split("+")[0]
    if built != running:
        return False, False, (
            f"diffkfc._C was built for torch {built} but torch {running} is running; rebuild with "
            "`pip install --no-build-isolation -e .`"
        )
    return True, info.get("cuda") == "1", ""


_EXT_LOADED, _EXT_CUDA, _EXT_REASON = _load_extension()


def _load_triton() -> tuple[object | None, str]:
    try:
        from .triton import dma as triton_dma
    except Exception as exc:  # triton missing or too old
        return None, f"triton kernels unavailable ({type(exc).__name__}: {exc})"
    return triton_dma, ""


_TRITON, _TRITON_REASON = _load_triton()


def extension_status() -> dict:
    """What was found at import: extension loaded, CUDA kernels built, Triton, reasons."""
    return {
        "extension": _EXT_LOADED,
        "cuda_kernels": _EXT_CUDA,
        "extension_reason": _EXT_REASON,
        "triton": _TRITON is not None,
        "triton_reason": _TRITON_REASON,
    }


def _triton_interpret() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def can_run(name: str, device: torch.device) -> tuple[bool, str]:
    """Whether backend ``name`` can run on tensors of ``device``, and why not."""
    dev = torch.device(device).type
    if name == "reference":
        return True, ""
    if name == "cpp":
        if not _EXT_LOADED:
            return False, _EXT_REASON
        return (dev == "cpu", "" if dev == "cpu" else f"cpp kernels run on CPU tensors, got {dev}")
    if name == "cuda":
        if not _EXT_LOADED:
            return False, _EXT_REASON
        if not _EXT_CUDA:
            return False, "diffkfc._C was built without CUDA kernels"
        return (dev == "cuda", "" if dev == "cuda" else f"cuda kernels run on CUDA tensors, got {dev}")
    if name == "triton":
        if _TRITON is None:
            return False, _TRITON_REASON
        if dev == "cuda" or (dev == "cpu" and _triton_interpret()):
            return True, ""
        return False, f"triton kernels need CUDA tensors (or TRITON_INTERPRET=1 on CPU), got {dev}"
    raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")


def available_backends(device: torch.device | str | None = None) -> list[str]:
    """Backends usable here (for ``device`` if given, else for any device present)."""
    devices = [torch.device(device)] if device is not None else [torch.device("cpu")]
    if device is None and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    return [b for b in BACKENDS if any(can_run(b, d)[0] for d in devices)]


# ----------------------------------------------------------------------------- choice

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


def _forced_backend() -> str | None:
    name = _forced.get()
    if name is None:
        env = os.environ.get("DIFFKFC_BACKEND")
        if env:
            name = _check_backend_name(env)
    return name


def _cuda_max_window() -> int:
    """Widest attention window the ``cuda`` DMA kernel is chosen for automatically
    (``DIFFKFC_CUDA_MAX_WINDOW``, default 32)."""
    env = os.environ.get("DIFFKFC_CUDA_MAX_WINDOW")
    if not env:
        return 32
    try:
        return int(env)
    except ValueError:
        raise ValueError(f"DIFFKFC_CUDA_MAX_WINDOW must be an int, got {env!r}") from None


@torch.compiler.assume_constant_result
def choose_backend(op: str, device: torch.device, window: int | None = None, dense: bool = True) -> str:
    """The backend ``op`` will use on ``device`` (forced one, else the fastest that can run).

    The automatic order is cuda → triton → cpp → reference, with one exception measured on
    an H100 (``benchmarks/RESULTS.md``): the ``cuda`` DMA kernel visits the keys of a band
    one by one, so for a wide ``window`` (> ``DIFFKFC_CUDA_MAX_WINDOW``, default 32; the
    global window of the last encoder block) the tensor-core ``triton`` kernel, or else
    dense SDPA (``reference``), is faster and is chosen instead — unless ``dense`` is False:
    few tokens valid, as :func:`dma_backend` (which :func:`dilated_mask_attention` calls)
    finds from the inputs.

    Under ``torch.compile`` the choice is made once, when the function is traced (the
    ``ContextVar`` holding a forced backend cannot be traced), and baked into the graph.
    """
    implemented = _OP_BACKENDS[op]
    forced = _forced_backend()
    if forced is not None and forced in implemented:
        ok, why = can_run(forced, device)
        if not ok:
            raise RuntimeError(f"{op}: forced backend {forced!r} cannot run: {why}")
        return forced
    too_wide = dense and window is not None and "cuda" in implemented and window > _cuda_max_window()
    for name in implemented:
        if name == "triton" and torch.device(device).type == "cpu":
            continue  # the Triton interpreter is for tests: used on CPU only when forced
        if name == "cuda" and too_wide:
            log.debug("%s: window %d > DIFFKFC_CUDA_MAX_WINDOW: skipping backend cuda", op, window)
            continue
        ok, why = can_run(name, device)
        if ok:
            return name
        log.debug("%s: skipping backend %s: %s", op, name, why)
    return "reference"


def _cuda_max_density(backward: bool) -> float:
    """Largest fraction of valid tokens for which the ``cuda`` DMA kernel is still chosen
    for a wide window (``DIFFKFC_CUDA_MAX_DENSITY``; default 1.0 — always — with a backward
    pass to come, 0.25 forward only)."""
    env = os.environ.get("DIFFKFC_CUDA_MAX_DENSITY")
    if not env:
        return 1.0 if backward else 0.25
    try:
        return float(env)
    except ValueError:
        raise ValueError(f"DIFFKFC_CUDA_MAX_DENSITY must be a number, got {env!r}") from None


def dma_backend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int) -> str:
    """The backend :func:`dilated_mask_attention` uses for these inputs.

    :func:`choose_backend`, refined for a wide window by the inputs: the ``cuda`` kernel
    only visits valid keys (its cost grows with the valid fraction), the tensor-core
    ``triton`` kernel and dense SDPA visit all of them. So a wide window still goes to
    ``cuda`` when at most ``DIFFKFC_CUDA_MAX_DENSITY`` of ``valid`` is set: 0.25 forward
    only (the crossover of the H100 op benchmark), and always when a backward pass
    follows — the ``paper`` training step measured 111.5 ms with ``cuda`` for the global
    block against 258.2 ms with ``triton`` on an H200 (``benchmarks/RESULTS.md``; likely
    Triton JIT compiles in the timed steps), and the op benchmark puts the two on par near
    the ~55 % valid tokens of training. Reading the fraction costs one host sync, which
    the ``cuda`` kernel makes anyway; a forced backend, ``torch.compile`` and a limit of 1
    skip it.
    """
    dense = True
    if (window > _cuda_max_window() and not _is_compiling() and _forced_backend() is None
            and can_run("cuda", q.device)[0]):
        backward = torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad)
        limit = _cuda_max_density(backward)
        dense = limit < 1.0 and int(valid.count_nonzero()) > limit * valid.numel()  # no host read at 1
    return choose_backend("dilated_mask_attention", q.device, window, dense)


# ----------------------------------------------------------------------------- checks


def _is_compiling() -> bool:
    return bool(getattr(torch, "compiler", None) and torch.compiler.is_compiling())


_FLOATS = (torch.float32, torch.float16, torch.bfloat16, torch.float64)


def _check_dma(q, k, v, valid, window) -> None:
    for name, t in (("q", q), ("k", k), ("v", v), ("valid", valid)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"dilated_mask_attention: {name} must be a torch.Tensor, got {type(t).__name__}")
    if q.dim() != 4:
        raise ValueError(f"dilated_mask_attention: q must be [B, H, N, Dh], got shape {tuple(q.shape)}")
    for name, t in (("k", k), ("v", v)):
        if t.shape != q.shape:
            raise ValueError(
                f"dilated_mask_attention: {name} must have q's shape [B, H, N, Dh] = {tuple(q.shape)}, "
                f"got {tuple(t.shape)}"
            )
        if t.dtype != q.dtype:
            raise TypeError(f"dilated_mask_attention: {name} dtype {t.dtype} != q dtype {q.dtype}")
        if t.device != q.device:
            raise ValueError(f"dilated_mask_attention: {name} is on {t.device}, q on {q.device}")
    if q.dtype not in _FLOATS:
        raise TypeError(f"dilated_mask_attention: q must be float32/float16/bfloat16/float64, got {q.dtype}")
    if valid.dtype != torch.bool:
        raise TypeError(f"dilated_mask_attention: valid must be a bool tensor, got {valid.dtype}")
    if valid.dim() != 2 or valid.shape[0] != q.shape[0] or valid.shape[1] != q.shape[2]:
        raise ValueError(
            f"dilated_mask_attention: valid must be [B, N] = [{q.shape[0]}, {q.shape[2]}], got {tuple(valid.shape)}"
        )
    if valid.device != q.device:
        raise ValueError(f"dilated_mask_attention: valid is on {valid.device}, q on {q.device}")
    _check_window("dilated_mask_attention", "window", window)


def _check_window(op: str, name: str, window) -> None:
    if isinstance(window, bool) or not isinstance(window, int):
        raise TypeError(f"{op}: {name} must be an int, got {type(window).__name__}")
    if window < 0:
        raise ValueError(f"{op}: {name} must be >= 0, got {window}")


# ----------------------------------------------------------------------------- DMA


def dilated_mask_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, window: int, scale: float | None = None
) -> torch.Tensor:
    """Dilated mask attention (SPEC §2.1, paper Eq. 6–7).

    Args:
        q, k, v: ``[B, H, N, Dh]`` float32 / float16 / bfloat16, or float64 (for gradcheck),
            any strides.
        valid: ``[B, N]`` bool, the valid tokens (keys that may be attended).
        window: int ``>= 0``; query ``i`` attends key ``j`` iff ``valid[b, j]`` and
            ``|i - j| <= window``. ``window >= N - 1`` is global attention.
        scale: score scale, default ``1 / sqrt(Dh)``.

    Returns:
        ``[B, H, N, Dh]`` in q's dtype; a query with no allowed key gets exactly 0 (and zero
        gradient).
    """
    _check_dma(q, k, v, valid, window)
    n = q.shape[2]
    window = min(int(window), max(n - 1, 0))
    scale = float(q.shape[-1] ** -0.5 if scale is None else scale)
    name = dma_backend(q, k, v, valid, window)
    if name == "reference":
        return reference.dilated_mask_attention(q, k, v, valid, window, scale)
    if name == "triton":
        return _TRITON.dilated_mask_attention(q, k, v, valid, window, scale)
    out, _ = torch.ops.diffkfc.dma_forward(q, k, v, valid, window, scale)
    return out


# ----------------------------------------------------------------------------- dilation


def dilate_mask(valid: torch.Tensor, window: int, pad: torch.Tensor | None = None) -> torch.Tensor:
    """Valid-token dilation (SPEC §2.2): ``any(valid[b, j] for |i - j| <= window) & pad[b, i]``.

    Args:
        valid: ``[B, N]`` bool. window: int ``>= 0``. pad: ``[B, N]`` bool, True on real frames.
    """
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool:
        raise TypeError(f"dilate_mask: valid must be a bool tensor, got {getattr(valid, 'dtype', type(valid))}")
    if valid.dim() != 2:
        raise ValueError(f"dilate_mask: valid must be [B, N], got shape {tuple(valid.shape)}")
    _check_window("dilate_mask", "window", window)
    if pad is not None:
        if not isinstance(pad, torch.Tensor) or pad.dtype != torch.bool:
            raise TypeError(f"dilate_mask: pad must be a bool tensor, got {getattr(pad, 'dtype', type(pad))}")
        if pad.shape != valid.shape:
            raise ValueError(f"dilate_mask: pad must have valid's shape {tuple(valid.shape)}, got {tuple(pad.shape)}")
    name = choose_backend("dilate_mask", valid.device)
    if name == "reference":
        return reference.dilate_mask(valid, window, pad)
    return torch.ops.diffkfc.dilate_mask(valid, int(window), pad)


# ----------------------------------------------------------------------------- DCT


def _check_dct(x, key_idx, key_val, half_window, n_basis, lengths, values: bool = True) -> torch.Tensor:
    """Argument checks; ``values`` adds the data-dependent ones (``lengths`` / ``key_idx``
    ranges), which read the tensors back to the host. The compiled ops make those checks
    themselves (the CUDA one with a single 4-byte read), so they are skipped for them."""
    for name, t in (("x", x), ("key_idx", key_idx), ("key_val", key_val)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"dct_smoothness: {name} must be a torch.Tensor, got {type(t).__name__}")
    if x.dim() != 3:
        raise ValueError(f"dct_smoothness: x must be [B, N, D], got shape {tuple(x.shape)}")
    if x.dtype not in _FLOATS:
        raise TypeError(f"dct_smoothness: x must be a float tensor, got {x.dtype}")
    b, n, d = x.shape
    if key_idx.dim() != 2 or key_idx.shape[0] != b:
        raise ValueError(f"dct_smoothness: key_idx must be [B, K] with B = {b}, got {tuple(key_idx.shape)}")
    if key_idx.dtype.is_floating_point or key_idx.dtype == torch.bool:
        raise TypeError(f"dct_smoothness: key_idx must be an integer tensor, got {key_idx.dtype}")
    if key_val.dim() != 3 or key_val.shape[:2] != key_idx.shape:
        raise ValueError(
            f"dct_smoothness: key_val must be [B, K, D] = [{b}, {key_idx.shape[1]}, {d}], got {tuple(key_val.shape)}"
        )
    if key_val.shape[2] != d:
        raise ValueError(f"dct_smoothness: key_val feature size {key_val.shape[2]} != x's {d}")
    _check_window("dct_smoothness", "half_window", half_window)
    _check_window("dct_smoothness", "n_basis", n_basis)
    if n_basis < 1:
        raise ValueError(f"dct_smoothness: n_basis must be >= 1, got {n_basis}")
    if lengths is None:
        lengths = torch.full((b,), n, dtype=torch.long, device=x.device)
    else:
        if not isinstance(lengths, torch.Tensor) or lengths.shape != (b,):
            raise ValueError(f"dct_smoothness: lengths must be a [B] = [{b}] tensor")
        lengths = lengths.to(device=x.device, dtype=torch.long)
    if values and not _is_compiling():
        if bool(((lengths < 1) | (lengths > n)).any()):
            raise ValueError(f"dct_smoothness: lengths must lie in [1, N={n}], got {lengths.tolist()}")
        bad = (key_idx < -1) | (key_idx >= lengths.to(key_idx.device)[:, None])
        if bool(bad.any()):
            b0, k0 = (int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"dct_smoothness: key_idx must lie in [-1, lengths[b]); key_idx[{b0}, {k0}] = "
                f"{int(key_idx[b0, k0])} with lengths[{b0}] = {int(lengths[b0])}"
            )
    return lengths


def dct_smoothness(
    x: torch.Tensor,
    key_idx: torch.Tensor,
    key_val: torch.Tensor,
    half_window: int,
    n_basis: int,
    lengths: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DCT transition loss (paper Eq. 4) and its gradient, batched (SPEC §2.3).

    Args:
        x: ``[B, N, D]`` motion (normalised features).
        key_idx: ``[B, K]`` keyframe frame indices, ``-1`` = none.
        key_val: ``[B, K, D]`` keyframe poses.
        half_window: ``l``; windows hold ``2 l + 1`` frames around each keyframe, shifted
            inward to fit ``[0, lengths[b])``.
        n_basis: ``m``, the low-frequency DCT bases kept.
        lengths: ``[B]`` real lengths (default ``N``).

    Returns:
        ``loss`` ``[B]`` float32 (float64 for float64 ``x``) and ``grad = ∂ Σ_b loss[b] / ∂x`` (x's dtype), zero on
        keyframe rows and padding. ``loss`` is differentiable in ``x`` through ``grad``.
    """
    name = choose_backend("dct_smoothness", x.device)
    lengths = _check_dct(x, key_idx, key_val, half_window, n_basis, lengths, values=name == "reference")
    if name == "reference":
        loss, grad = reference.dct_smoothness(x.detach(), key_idx, key_val, half_window, n_basis, lengths)
        if x.requires_grad:
            loss = _ReferenceDCTGrad.apply(x, loss, grad)
        return loss, grad
    args = (x, key_idx.to(device=x.device, dtype=torch.long), key_val.to(x.dtype), lengths, int(half_window),
            int(n_basis))
    if _is_compiling():
        return torch.ops.diffkfc.dct_smoothness(*args)
    try:
        return torch.ops.diffkfc.dct_smoothness(*args)
    except RuntimeError as exc:  # the op's range checks: the public error type is ValueError
        msg = str(exc).splitlines()[0] if str(exc) else ""
        if msg.startswith(("dct_smoothness: key_idx must lie", "dct_smoothness: lengths must lie")):
            raise ValueError(msg) from None
        raise


class _ReferenceDCTGrad(torch.autograd.Function):
    """Attach the precomputed gradient to the reference loss (autograd through x)."""

    @staticmethod
    def forward(ctx, x, loss, grad):
        ctx.save_for_backward(grad)
        return loss.clone()

    @staticmethod
    def backward(ctx, grad_loss):
        (grad,) = ctx.saved_tensors
        return (grad_loss.to(grad.dtype)[:, None, None] * grad), None, None


# ----------------------------------------------------------------------------- registration


def _register_compiled_ops() -> None:
    """Fake (meta) kernels and autograd formulas of the compiled ops."""
    lib = "diffkfc::"

    @torch.library.register_fake(lib + "dma_forward")
    def _dma_forward_fake(q, k, v, valid, window, scale):
        return torch.empty_like(q, memory_format=torch.contiguous_format), q.new_empty(q.shape[:3], dtype=torch.float32)

    @torch.library.register_fake(lib + "dma_backward")
    def _dma_backward_fake(grad_out, q, k, v, valid, out, lse, window, scale):
        mk: Callable = lambda t: torch.empty_like(t, memory_format=torch.contiguous_format)  # noqa: E731
        return mk(q), mk(k), mk(v)

    @torch.library.register_fake(lib + "dilate_mask")
    def _dilate_fake(valid, window, pad):
        return torch.empty_like(valid)

    @torch.library.register_fake(lib + "dct_smoothness")
    def _dct_fake(x, key_idx, key_val, lengths, half_window, n_basis):
        loss_dtype = torch.float64 if x.dtype == torch.float64 else torch.float32  # as reference.dct_smoothness
        return x.new_empty((x.shape[0],), dtype=loss_dtype), torch.empty_like(x, memory_format=torch.contiguous_format)

    def _dma_setup(ctx, inputs, output):
        q, k, v, valid, window, scale = inputs
        out, lse = output
        ctx.mark_non_differentiable(lse)  # the backward formula covers out only
        ctx.save_for_backward(q, k, v, valid, out, lse)
        ctx.window, ctx.scale = window, scale

    def _dma_backward(ctx, grad_out, grad_lse):
        q, k, v, valid, out, lse = ctx.saved_tensors
        dq, dk, dv = torch.ops.diffkfc.dma_backward(grad_out, q, k, v, valid, out, lse, ctx.window, ctx.scale)
        return dq, dk, dv, None, None, None

    torch.library.register_autograd(lib + "dma_forward", _dma_backward, setup_context=_dma_setup)

    def _dct_setup(ctx, inputs, output):
        ctx.save_for_backward(output[1])

    def _dct_backward(ctx, grad_loss, grad_grad):
        (grad,) = ctx.saved_tensors
        return grad_loss.to(grad.dtype)[:, None, None] * grad, None, None, None, None, None

    torch.library.register_autograd(lib + "dct_smoothness", _dct_backward, setup_context=_dct_setup)


if _EXT_LOADED:
    _register_compiled_ops()
