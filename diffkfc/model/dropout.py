"""Dropout whose keep masks come from a cheap counter hash, for the compiled training step.

Inductor fuses dropout into the kernels around it (the GELU, the residual add and the next
LayerNorm) but draws every element's number with one Philox-4x32-10 call of its own (ten rounds
of 32-bit multiplies for one number): a GELU + dropout over ``[64, 134, 1024]`` bf16 took
43 µs on an H200 where its bytes need ~10 (``benchmarks/RESULTS.md``), which we read as
the integer work of the draws. Here an element's number is two rounds of
MurmurHash3's 32-bit finaliser (``fmix32``, ~16 operations) of its flat index and a 32-bit
seed of the call site::

    h = fmix32(fmix32(index) + seed)          kept where  (h >> 8) >= round(p · 2^24)

written in plain ``int32`` tensor operations, so Inductor fuses the hash into the same
kernels (the index is an ``arange`` it folds into its indexing) and may recompute the mask
in the backward instead of storing it. ``fmix32`` is a bijection of 32-bit words, so the
elements of one call never share a number; two calls share numbers only at scattered
coincidences (``fmix32(i) + s_a == fmix32(j) + s_b``), as two independent streams would.

The seeds are drawn with the step's other random numbers (one ``int32`` per call site,
:attr:`diffkfc.training.losses.TrainingDraws.dropout_seeds`), so a step's masks depend on
its seed only: the same on resume, the same in a recorded CUDA graph. :class:`SeededDropout`
is :class:`torch.nn.Dropout` when called without seeds (eager training, the pure-PyTorch
path, evaluation), so checkpoints and every other caller are unchanged.

``DIFFKFC_TRAIN_DROPOUT`` picks where the hash is used (:func:`train_dropout`).
"""
from __future__ import annotations

import os

import torch
from torch import nn

__all__ = ["SeededDropout", "SeededSequential", "number_sites", "hash_keep", "hash_dropout", "effective_rate", "fmix32",
           "train_dropout", "TRAIN_DROPOUTS", "uses_hash_dropout"]

TRAIN_DROPOUTS = ("auto", "hash", "native")

# fmix32's odd multipliers 0x85EBCA6B and 0xC2B2AE35 as signed int32 (same low 32 bits)
_M1 = 0x85EBCA6B - (1 << 32)
_M2 = 0xC2B2AE35 - (1 << 32)
_BITS = 24  # bits of h compared with p (keep rates in steps of 2^-24)
#: whether ``auto`` takes the hash (the compiled training step on CUDA); off: measured slower
#: (17.7 against 16.6 ms a training step on an H100, 2026-12-24; that run was the first on a
#: fresh machine, which read slow every time before bench_train collected the warm-up's garbage
#: before timing, so it is to be re-timed before this changes)
AUTO_HASH = False


def train_dropout() -> str:
    """``DIFFKFC_TRAIN_DROPOUT``: ``auto`` (unset; the hash in the compiled training step on
    CUDA where :data:`AUTO_HASH` is on), ``hash`` (the hash wherever the training step passes seeds: also eager and on
    the CPU, for tests and measurements) or ``native`` (``torch.nn.Dropout`` everywhere, as
    Inductor compiles it: one Philox call an element)."""
    mode = os.environ.get("DIFFKFC_TRAIN_DROPOUT") or "auto"
    if mode not in TRAIN_DROPOUTS:
        raise ValueError(f"DIFFKFC_TRAIN_DROPOUT must be one of {TRAIN_DROPOUTS}, got {mode!r}")
    return mode


def uses_hash_dropout(device: torch.device, compiled: bool) -> bool:
    """Whether a training step on ``device`` (its loss ``compiled`` or not) draws hash-dropout seeds."""
    mode = train_dropout()
    if mode == "native":
        return False
    if mode == "hash":
        return True
    if not AUTO_HASH:
        return False
    from ..ops.choice import forced_backend

    return compiled and torch.device(device).type == "cuda" and forced_backend() != "reference"


def _shr(h: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int32 words (torch shifts signed words arithmetically)."""
    return (h >> bits) & ((1 << (32 - bits)) - 1)


def fmix32(h: torch.Tensor) -> torch.Tensor:
    """MurmurHash3's 32-bit finaliser on ``int32`` words (wrapping multiplies)."""
    h = h ^ _shr(h, 16)
    h = h * _M1
    h = h ^ _shr(h, 13)
    h = h * _M2
    return h ^ _shr(h, 16)


def hash_keep(shape: tuple[int, ...] | torch.Size, p: float, seed: torch.Tensor | int,
              device: torch.device | str | None = None) -> torch.Tensor:
    """The bool keep mask of :func:`hash_dropout` for a contiguous tensor of ``shape``."""
    if isinstance(seed, torch.Tensor):
        device = seed.device if device is None else device
        seed = seed.to(torch.int32)
    numel = 1
    for s in shape:  # (no int(): sizes may be symbolic under torch.compile)
        numel = numel * s
    if numel >= 1 << 31:
        raise ValueError(f"hash_keep: at most 2^31 - 1 elements, got {numel}")
    index = torch.arange(numel, device=device, dtype=torch.int32).view(tuple(shape))
    h = fmix32(fmix32(index) + seed)
    return _shr(h, 32 - _BITS) >= round(float(p) * (1 << _BITS))


def hash_dropout(x: torch.Tensor, p: float, seed: torch.Tensor | int) -> torch.Tensor:
    """Inverted dropout of ``x`` at rate ``p`` with the keep mask of :func:`hash_keep` (the
    mask of ``x``'s shape, by flat index of its elements in row-major order)."""
    if not 0.0 <= p < 1.0:
        raise ValueError(f"hash_dropout: p must lie in [0, 1), got {p}")
    if p == 0.0:
        return x
    keep = hash_keep(x.shape, p, seed, x.device)
    scale = 1.0 / (1.0 - effective_rate(p))
    return torch.where(keep, x * scale, torch.zeros((), dtype=x.dtype, device=x.device))


def effective_rate(p: float) -> float:
    """The drop probability :func:`hash_keep` draws at: ``round(p · 2^24) / 2^24`` (within
    ``2^-25`` of ``p``); :func:`hash_dropout` scales the kept values by its exact ``1 / (1 - rate)``."""
    return round(float(p) * (1 << _BITS)) / (1 << _BITS)


class SeededDropout(nn.Dropout):
    """:class:`torch.nn.Dropout` that, called with the step's ``seeds`` (``int32 [S]``) in
    training mode, draws its mask with :func:`hash_dropout` and seed ``seeds[site]``.
    ``site`` is numbered by :func:`number_sites` (each site of a model its own)."""

    site: int = -1

    def forward(self, x: torch.Tensor, seeds: torch.Tensor | None = None) -> torch.Tensor:
        if seeds is None or not self.training or self.p == 0.0:
            return super().forward(x)
        if self.site < 0 or self.site >= seeds.shape[0]:
            raise ValueError(f"SeededDropout: site {self.site} has no seed among {seeds.shape[0]} "
                             "(number the model's sites with number_sites)")
        return hash_dropout(x, self.p, seeds[self.site])


class SeededSequential(nn.Sequential):
    """:class:`torch.nn.Sequential` that hands ``seeds`` to its :class:`SeededDropout` layers
    (the same parameters and state-dict keys as the plain one)."""

    def forward(self, x: torch.Tensor, seeds: torch.Tensor | None = None) -> torch.Tensor:
        for layer in self:
            x = layer(x, seeds) if isinstance(layer, SeededDropout) else layer(x)
        return x


def number_sites(module: nn.Module) -> int:
    """Number the :class:`SeededDropout` layers of ``module`` 0, 1, ... in module order and
    return how many there are (the seeds a training step draws for it)."""
    count = 0
    for m in module.modules():
        if isinstance(m, SeededDropout):
            m.site = count
            count += 1
    return count
