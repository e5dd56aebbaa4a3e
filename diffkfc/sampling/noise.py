"""Counter-based Gaussian noise: one vectorised draw for a batch of per-row seeds.

A row's noise is a pure function of ``(row seed, draw index, element index)``: Philox4x32-10
(Salmon et al., "Parallel random numbers: as easy as 1, 2, 3", SC 2011; the generator of
cuRAND and of torch's CUDA generator) with key = the row's 64-bit seed and counter =
``(element group, 0, draw, 0)``, then Box–Muller on its four 32-bit words (two normals per
pair). Element ``e = frame · D + feature`` of a row comes from group ``e // 4``, so frames
``[0, length)`` of a row do not depend on the batch it is in, on its position there, or on
the padded length ``N``; every draw of a batch is ONE set of elementwise torch ops (no
Python loop over rows, no host sync), on any device.

Integer arithmetic is on int64 tensors holding 32-bit words; the 32×32 → 64-bit products
of Philox are split into 16-bit limbs so that nothing overflows int64.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

__all__ = ["philox4x32", "row_normal", "seed_keys"]

_MASK = 0xFFFFFFFF
_M0, _M1 = 0xD2511F53, 0xCD9E8D57  # Philox4x32 multipliers
_W0, _W1 = 0x9E3779B9, 0xBB67AE85  # Weyl key increments
_ROUNDS = 10


def _mulhilo(a: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(hi, lo)`` 32-bit words of ``a · m`` (``a`` int64 in ``[0, 2^32)``, ``m`` a 32-bit constant)."""
    t1 = a * (m & 0xFFFF)  # < 2^48
    t2 = a * (m >> 16)  # < 2^48
    lo = (t1 + ((t2 & 0xFFFF) << 16)) & _MASK
    hi = (t2 + (t1 >> 16)) >> 16
    return hi, lo


def philox4x32(c0: torch.Tensor, c1: torch.Tensor, c2: torch.Tensor, c3: torch.Tensor,
               k0: torch.Tensor, k1: torch.Tensor, rounds: int = _ROUNDS) -> tuple[torch.Tensor, ...]:
    """Philox4x32-``rounds`` of counter ``(c0, c1, c2, c3)`` under key ``(k0, k1)``.

    Every argument is an int64 tensor of 32-bit words (they broadcast together); returns
    the four output words (int64 in ``[0, 2^32)``).
    """
    for r in range(rounds):
        if r:
            k0 = (k0 + _W0) & _MASK
            k1 = (k1 + _W1) & _MASK
        hi0, lo0 = _mulhilo(c0, _M0)
        hi1, lo1 = _mulhilo(c2, _M1)
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
    return c0, c1, c2, c3


def seed_keys(seeds: Sequence[int], device) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row Philox keys ``([B, 1], [B, 1])`` from 64-bit seeds (low and high word)."""
    s = [int(v) & 0xFFFFFFFFFFFFFFFF for v in seeds]
    k0 = torch.tensor([v & _MASK for v in s], dtype=torch.int64, device=device)[:, None]
    k1 = torch.tensor([v >> 32 for v in s], dtype=torch.int64, device=device)[:, None]
    return k0, k1


def row_normal(keys: tuple[torch.Tensor, torch.Tensor], draw: int, n: int, d: int,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal ``[B, n, d]``: row ``b`` from key ``keys[b]``, draw number ``draw``.

    Element ``(f, j)`` of a row depends only on the row's key, ``draw`` and ``f · d + j``.
    """
    k0, k1 = keys
    device = k0.device
    total = n * d
    groups = (total + 3) // 4
    c0 = torch.arange(groups, dtype=torch.int64, device=device)[None]
    zero = torch.zeros((), dtype=torch.int64, device=device)
    c2 = torch.full((), int(draw) & _MASK, dtype=torch.int64, device=device)
    w0, w1, w2, w3 = philox4x32(c0, zero, c2, zero, k0, k1)
    scale = 2.0 ** -32
    # Box–Muller: u1 in (0, 1] (no log 0), u2 in [0, 1]
    r01 = torch.sqrt(-2.0 * torch.log((w0.to(torch.float32) + 1.0) * scale))
    r23 = torch.sqrt(-2.0 * torch.log((w2.to(torch.float32) + 1.0) * scale))
    a01 = (2.0 * math.pi * scale) * w1.to(torch.float32)
    a23 = (2.0 * math.pi * scale) * w3.to(torch.float32)
    z = torch.stack([r01 * torch.cos(a01), r01 * torch.sin(a01), r23 * torch.cos(a23), r23 * torch.sin(a23)], -1)
    b = k0.shape[0]
    return z.view(b, groups * 4)[:, :total].reshape(b, n, d).to(dtype)
