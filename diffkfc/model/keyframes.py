"""Keyframe conditions as a small frozen dataclass of typed tensors (STYLE item 11)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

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

        placement: ``[B, N, 5]`` where each keyframe puts the body in the motion's
            canonical frame (frame 0's root at the origin, facing +z): root x, z, height,
            heading sin, cos (:data:`diffkfc.data.PLACEMENT_CHANNELS`, from
            :func:`diffkfc.data.features_to_placement`), in metres; read only where
            ``placed``. ``None`` = no keyframe is placed.
        placed: bool ``[B, N]``: keyframes whose placement is given (a subset of the
            keyframe frames); the others are pose-only keyframes. ``None`` with
            ``placement``.

    A per-frame mask is the per-feature mask with every feature of a keyframe set; the
    model embeds ``[where(mask, values, 0) ‖ mask ‖ where(placed, placement, 0) ‖ placed]``
    per frame, so both forms take the same path.
    """

    mask: torch.Tensor
    values: torch.Tensor
    placement: Optional[torch.Tensor] = None
    placed: Optional[torch.Tensor] = None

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
        pl, placed = self.placement, self.placed
        if (pl is None) != (placed is None):
            raise ValueError("Keyframes.placement and Keyframes.placed must be given together")
        if pl is not None:
            if not isinstance(pl, torch.Tensor) or not pl.dtype.is_floating_point or pl.shape != (*values.shape[:2], 5):
                raise ValueError(f"Keyframes.placement must be a float [B, N, 5] = {(*values.shape[:2], 5)} tensor, "
                                 f"got {getattr(pl, 'dtype', type(pl).__name__)} {tuple(getattr(pl, 'shape', ()))}")
            if not isinstance(placed, torch.Tensor) or placed.dtype != torch.bool or placed.shape != values.shape[:2]:
                raise ValueError(f"Keyframes.placed must be a bool [B, N] = {tuple(values.shape[:2])} tensor")
            if pl.device != values.device or placed.device != values.device:
                raise ValueError("Keyframes.placement / placed must be on values' device")
            if not _is_compiling():
                if bool((placed & ~self.frame_mask()).any()):
                    raise ValueError("Keyframes.placed marks a frame that is not a keyframe (placed must be within mask)")
                if bool((~torch.isfinite(pl)).any(-1).logical_and(placed).any()):
                    raise ValueError("Keyframes.placement holds NaN/inf where placed is True")

    @classmethod
    def _derived(cls, mask: torch.Tensor, values: torch.Tensor, placement: torch.Tensor | None = None,
                 placed: torch.Tensor | None = None) -> "Keyframes":
        """Build from tensors derived from checked ones, skipping the (host-syncing) checks."""
        out = object.__new__(cls)
        object.__setattr__(out, "mask", mask)
        object.__setattr__(out, "values", values)
        object.__setattr__(out, "placement", placement)
        object.__setattr__(out, "placed", placed)
        return out

    @property
    def has_placement(self) -> bool:
        return self.placement is not None

    def placed_mask(self) -> torch.Tensor:
        """bool ``[B, N]``: placed keyframes (all False without placement)."""
        if self.placed is None:
            return torch.zeros(self.values.shape[:2], dtype=torch.bool, device=self.values.device)
        return self.placed

    def placement_or_zeros(self) -> torch.Tensor:
        """``[B, N, 5]`` placement with every entry not placed set to 0."""
        if self.placement is None:
            return self.values.new_zeros((*self.values.shape[:2], 5))
        return torch.where(self.placed[..., None], self.placement.to(self.values.dtype),
                           torch.zeros((), dtype=self.values.dtype, device=self.values.device))

    def with_placement(self, placement: torch.Tensor, placed: torch.Tensor | None = None) -> "Keyframes":
        """These keyframes with ``placement`` ``[B, N, 5]`` given at ``placed`` (default: every keyframe frame)."""
        placed = self.frame_mask() if placed is None else placed
        return Keyframes(self.mask, self.values, placement, placed & self.frame_mask())

    def without_placement(self, which: torch.Tensor | None = None) -> "Keyframes":
        """Pose-only keyframes for rows ``which`` (bool ``[B]``; default all rows)."""
        if self.placed is None:
            return self
        if which is None:
            return Keyframes._derived(self.mask, self.values)
        keep = ~which.to(self.placed.device)[:, None]
        return Keyframes._derived(self.mask, self.values, self.placement, self.placed & keep)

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
        placed = None if self.placed is None else self.placed & keep[:, None]
        keep = keep.view(-1, *([1] * (self.mask.dim() - 1)))
        return Keyframes._derived(self.mask & keep, self.values, self.placement, placed)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "Keyframes":
        pl = None if self.placement is None else self.placement.to(device=device, dtype=dtype)
        placed = None if self.placed is None else self.placed.to(device)
        return Keyframes._derived(self.mask.to(device), self.values.to(device=device, dtype=dtype), pl, placed)

    def pad_frames(self, frames: int) -> "Keyframes":
        """These keyframes over ``frames >= N`` frames (the new frames hold no keyframe)."""
        n = self.values.shape[1]
        if frames < n:
            raise ValueError(f"Keyframes.pad_frames: frames must be >= N = {n}, got {frames}")
        if frames == n:
            return self
        extra = frames - n

        def grow(t: torch.Tensor | None) -> torch.Tensor | None:
            if t is None:
                return None
            return torch.cat([t, t.new_zeros((t.shape[0], extra, *t.shape[2:]))], dim=1)

        return Keyframes._derived(grow(self.mask), grow(self.values), grow(self.placement), grow(self.placed))

    @staticmethod
    def cat(*items: "Keyframes") -> "Keyframes":
        """Concatenate along the batch (per-frame masks are widened if the forms differ)."""
        if not items:
            raise ValueError("Keyframes.cat needs at least one Keyframes")
        if len({k.per_feature for k in items}) > 1:
            masks = [k.feature_mask() for k in items]
        else:
            masks = [k.mask for k in items]
        pl = placed = None
        if any(k.has_placement for k in items):
            pl = torch.cat([k.placement_or_zeros() for k in items])
            placed = torch.cat([k.placed_mask() for k in items])
        return Keyframes._derived(torch.cat(masks), torch.cat([k.values for k in items]), pl, placed)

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
