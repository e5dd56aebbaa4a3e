"""Keyframe conditions as a small frozen dataclass of typed tensors (STYLE item 11)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Keyframes"]


def _is_compiling() -> bool:
    return bool(getattr(torch, "compiler", None) and torch.compiler.is_compiling())


@dataclass(frozen=True)
class Keyframes:
    """Given poses of a batch of motions.

    Attributes:
        mask: bool ``[B, N]`` (whole frames given) or ``[B, N, D]`` (individual features
            given, e.g. lower-body features on every frame for body-part editing).
        values: ``[B, N, D]`` normalised features; read only where ``mask`` is True
            (other entries may hold anything, NaN included).

    A per-frame mask is the per-feature mask with every feature of a keyframe set; the
    model embeds ``[where(mask, values, 0) ‖ mask]`` per frame, so both forms take the
    same path.
    """

    mask: torch.Tensor
    values: torch.Tensor

    def __post_init__(self) -> None:
        mask, values = self.mask, self.values
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"Keyframes.mask must be a bool tensor, got {getattr(mask, 'dtype', type(mask).__name__)}")
        if not isinstance(values, torch.Tensor) or not values.dtype.is_floating_point:
            raise TypeError(
                f"Keyframes.values must be a float tensor, got {getattr(values, 'dtype', type(values).__name__)}"
            )
        if values.dim() != 3:
            raise ValueError(f"Keyframes.values must be [B, N, D], got shape {tuple(values.shape)}")
        if mask.shape != values.shape[:2] and mask.shape != values.shape:
            raise ValueError(
                f"Keyframes.mask must be [B, N] = {tuple(values.shape[:2])} or [B, N, D] = {tuple(values.shape)}, "
                f"got {tuple(mask.shape)}"
            )
        if mask.device != values.device:
            raise ValueError(f"Keyframes.mask is on {mask.device}, values on {values.device}")
        if not _is_compiling() and bool(torch.isnan(values).logical_and(self.feature_mask()).any()):
            raise ValueError("Keyframes.values holds NaN where mask is True (keyframe poses must be finite)")

    @classmethod
    def _derived(cls, mask: torch.Tensor, values: torch.Tensor) -> "Keyframes":
        """Build from tensors derived from checked ones, skipping the (host-syncing) NaN check."""
        out = object.__new__(cls)
        object.__setattr__(out, "mask", mask)
        object.__setattr__(out, "values", values)
        return out

    # ------------------------------------------------------------------ views
    @property
    def per_feature(self) -> bool:
        return self.mask.dim() == 3

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)  # type: ignore[return-value]

    def feature_mask(self) -> torch.Tensor:
        """bool ``[B, N, D]``: which entries are given."""
        if self.per_feature:
            return self.mask
        return self.mask[..., None].expand(self.values.shape)

    def frame_mask(self) -> torch.Tensor:
        """bool ``[B, N]``: frames with at least one given feature."""
        return self.mask.any(-1) if self.per_feature else self.mask

    def masked_values(self) -> torch.Tensor:
        """``values`` with every entry not given set to 0."""
        return torch.where(self.feature_mask(), self.values, torch.zeros((), dtype=self.values.dtype, device=self.values.device))

    def count(self) -> torch.Tensor:
        """``[B]`` int64: keyframes (frames with any given feature) per row."""
        return self.frame_mask().sum(-1)

    # ------------------------------------------------------------------ edits
    def drop(self, which: torch.Tensor) -> "Keyframes":
        """Keyframes with rows ``which`` (bool ``[B]``) emptied (the keyframe-dropped condition)."""
        if not isinstance(which, torch.Tensor) or which.dtype != torch.bool or which.shape != self.mask.shape[:1]:
            raise ValueError(f"Keyframes.drop: which must be a bool [B] = [{self.mask.shape[0]}] tensor")
        keep = ~which.to(self.mask.device)
        keep = keep.view(-1, *([1] * (self.mask.dim() - 1)))
        return Keyframes._derived(self.mask & keep, self.values)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "Keyframes":
        return Keyframes._derived(self.mask.to(device), self.values.to(device=device, dtype=dtype))

    @staticmethod
    def cat(*items: "Keyframes") -> "Keyframes":
        """Concatenate along the batch (per-frame masks are widened if the forms differ)."""
        if not items:
            raise ValueError("Keyframes.cat needs at least one Keyframes")
        if len({k.per_feature for k in items}) > 1:
            masks = [k.feature_mask() for k in items]
        else:
            masks = [k.mask for k in items]
        return Keyframes._derived(torch.cat(masks), torch.cat([k.values for k in items]))

    # ------------------------------------------------------------------ builders
    @classmethod
    def empty(cls, batch: int, frames: int, features: int, device: torch.device | str | None = None,
              dtype: torch.dtype = torch.float32) -> "Keyframes":
        """No keyframes at all (the text-only condition)."""
        return cls(
            torch.zeros(batch, frames, dtype=torch.bool, device=device),
            torch.zeros(batch, frames, features, dtype=dtype, device=device),
        )

    @classmethod
    def from_indices(cls, key_idx: torch.Tensor, values: torch.Tensor) -> "Keyframes":
        """Per-frame keyframes at ``key_idx`` (int ``[B, K]``, ``-1`` = none) with poses from ``values`` ``[B, N, D]``."""
        if not isinstance(key_idx, torch.Tensor) or key_idx.dtype.is_floating_point or key_idx.dtype == torch.bool:
            raise TypeError("Keyframes.from_indices: key_idx must be an integer tensor [B, K]")
        if values.dim() != 3 or key_idx.dim() != 2 or key_idx.shape[0] != values.shape[0]:
            raise ValueError(
                f"Keyframes.from_indices: key_idx must be [B, K] and values [B, N, D] with the same B, "
                f"got {tuple(key_idx.shape)} and {tuple(values.shape)}"
            )
        n = values.shape[1]
        key_idx = key_idx.to(values.device, torch.long)
        if not _is_compiling() and bool(((key_idx < -1) | (key_idx >= n)).any()):
            raise ValueError(f"Keyframes.from_indices: key_idx must lie in [-1, N={n}), got {key_idx.tolist()}")
        mask = torch.zeros(values.shape[:2], dtype=torch.bool, device=values.device)
        ok = key_idx >= 0
        rows = torch.arange(values.shape[0], device=values.device)[:, None].expand_as(key_idx)
        mask[rows[ok], key_idx[ok]] = True
        return cls(mask, values)

    def indices(self, fill: int = -1) -> torch.Tensor:
        """int64 ``[B, K]`` (K = most keyframes in a row): frame indices, padded with ``fill``."""
        fm = self.frame_mask()
        k = int(fm.sum(-1).max()) if fm.numel() else 0
        pos = torch.arange(fm.shape[1], device=fm.device).expand_as(fm)
        keyed = torch.where(fm, pos, torch.full_like(pos, fm.shape[1]))
        idx = keyed.sort(-1).values[:, :k]
        return torch.where(idx == fm.shape[1], torch.full_like(idx, fill), idx)
