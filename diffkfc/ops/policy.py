"""The automatic backend choice: order of preference and thresholds, each with its measurement.

Every number the chooser (:mod:`diffkfc.ops.choice`) uses is here, with the environment
variable that overrides it and the measurement it comes from (``benchmarks/RESULTS.md``,
``docs/DESIGN.md`` "Backend choice").

``PREFERENCE`` — ``cuda, triton, cpp, reference``: the first backend that implements the op
  and can run on the inputs is taken. On a GPU, ``cuda`` is 5–12× dense masked SDPA forward
  (fp32) for the model's narrow windows (2–8) and ``triton`` 1.4–3.4×
  (RESULTS.md, "GPU — NVIDIA H100 … 2026-12-15"); on a CPU ``cpp`` is 6–60× SDPA forward
  (RESULTS.md, "CPU — Intel Xeon, 2 cores … 2026-12-14").

``TRITON_ON_CPU = False`` — the Triton interpreter (``TRITON_INTERPRET=1``) runs each tile in
  NumPy; it is used on CPU tensors only when forced (tests), never chosen.

:func:`cuda_max_window` — ``DIFFKFC_CUDA_MAX_WINDOW``, default 32: the widest attention
  window sent to ``cuda`` over dense tokens. Its kernel visits a band's keys one by one and
  measured 0.1–0.9× SDPA for the global window over all-valid tokens (B64 H8 N196 up to
  B2 H8 N4096), where ``triton`` was 1.4–3.1× SDPA forward (RESULTS.md, H100 table, rows
  "w=global valid=100%"); at windows 2 and 8 ``cuda`` wins everywhere. 32 sits between the
  measured windows (8 and global); windows between were not measured.

:func:`cuda_max_density` — ``DIFFKFC_CUDA_MAX_DENSITY``: a window wider than the limit above
  still goes to ``cuda`` while at most this fraction of the tokens is valid (the ``cuda``
  kernel visits valid keys only, so its cost grows with the fraction; ``triton`` and SDPA
  visit all keys).
  * forward only, 0.25: the H100 global-window rows (B64 H8 N196) give ``cuda`` 0.048 ms
    at 5 % and 0.478 ms at 100 % valid in bf16 against ``triton``'s 0.132–0.147 ms: a cost
    linear in the fraction crosses near 0.23 (fp32: 0.056 / 0.495 against 0.239, near
    0.45; the lower crossing is kept).
  * with a backward pass to come, 0 (never ``cuda``: the wide-window backend below, and
    no host read). Measured at the model level on an H200 (RESULTS.md, "Issue 16, ninth
    session"): the eager ``paper`` training step (batch 64, bf16) took 42.9 ms with the
    global block on dense SDPA, 48.6 ms on ``triton`` and 67.6 ms on ``cuda`` (the former
    default, 1.0; the ``cuda`` row in a second call on the same warm machine). The op
    benchmark ranks ``cuda`` last too (B128 H8 N196 bf16, all tokens valid, forward +
    backward, GPU / wall time: ``cuda`` 3.26 / 3.28 ms, ``triton`` 0.33 / 1.23, dense masked
    SDPA 0.55 / 0.94; RESULTS.md, "eighth session"): eagerly ``triton``'s launches cost
    more than its GPU time saves. The
    compiled step with the global block on ``triton`` or SDPA is still to be timed.

:func:`wide_backend` — ``DIFFKFC_WIDE_BACKEND``, ``triton`` or ``reference`` (dense SDPA):
  which backend takes a wide window over dense tokens once ``cuda`` is passed over. Default
  ``triton`` forward only (its tensor-core forward, GPU / wall time 0.095 / 0.121 ms
  against masked SDPA's 0.211 / 0.227 ms for the global window over all-valid tokens,
  same H200 run) and ``reference`` with a
  backward pass to come (the model-level times above); the variable sets both.

Thresholds inside the kernels stay with them: the CPU kernel's switch to blocked GEMMs
(``csrc/cpu/dma.cpp``, measured crossover 12–17 keys on a Xeon) and the Triton tile sizes
(``diffkfc/triton/dma.py``).
"""
from __future__ import annotations

import os

__all__ = ["PREFERENCE", "TRITON_ON_CPU", "cuda_max_window", "cuda_max_density", "wide_backend"]

PREFERENCE = ("cuda", "triton", "cpp", "reference")
TRITON_ON_CPU = False

CUDA_MAX_WINDOW = 32
CUDA_MAX_DENSITY_FORWARD = 0.25
CUDA_MAX_DENSITY_BACKWARD = 0.0
WIDE_BACKEND_FORWARD = "triton"
WIDE_BACKEND_BACKWARD = "reference"
WIDE_BACKENDS = ("triton", "reference")


def _env(name: str, default, kind):
    value = os.environ.get(name)
    if not value:
        return default
    try:
        return kind(value)
    except ValueError:
        raise ValueError(f"{name} must be {'an int' if kind is int else 'a number'}, got {value!r}") from None


def cuda_max_window() -> int:
    """Widest window the ``cuda`` DMA kernel is chosen for over dense tokens
    (``DIFFKFC_CUDA_MAX_WINDOW``, default 32)."""
    return _env("DIFFKFC_CUDA_MAX_WINDOW", CUDA_MAX_WINDOW, int)


def cuda_max_density(backward: bool) -> float:
    """Largest valid-token fraction for which ``cuda`` keeps a wide window
    (``DIFFKFC_CUDA_MAX_DENSITY``; default 0.25 forward only, 0 with a backward pass to come)."""
    return _env("DIFFKFC_CUDA_MAX_DENSITY", CUDA_MAX_DENSITY_BACKWARD if backward else CUDA_MAX_DENSITY_FORWARD,
                float)


def wide_backend(backward: bool = False) -> str:
    """The backend for a wide window over dense tokens (``DIFFKFC_WIDE_BACKEND``: ``triton``
    or ``reference``, dense SDPA; default ``triton`` forward only, ``reference`` with a
    backward pass to come)."""
    name = os.environ.get("DIFFKFC_WIDE_BACKEND") or (WIDE_BACKEND_BACKWARD if backward else WIDE_BACKEND_FORWARD)
    if name not in WIDE_BACKENDS:
        raise ValueError(f"DIFFKFC_WIDE_BACKEND must be one of {WIDE_BACKENDS}, got {name!r}")
    return name
