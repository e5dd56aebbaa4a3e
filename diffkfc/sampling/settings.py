"""Sampling settings and results (frozen dataclasses, keyword-only; SPEC §4, STYLE items 12–13).

Defaults follow the paper: DDPM over all 1000 steps, keyframe guidance ``s = 2.5``,
transition guidance ``r = 100`` at every step. The paper does not give the DCT window or
the number of bases; we use ``half_window = 5`` (11 frames, 0.55 s at 20 fps) and
``n_basis = 4``. ``sampler="ddim", steps=50`` is the fast setting.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["SampleSettings", "SampleResult", "SAMPLERS", "MODES", "TG_MODES"]

SAMPLERS = ("ddpm", "ddim")
MODES = ("diffkfc", "inpaint", "grad")
TG_MODES = ("x0", "exact", "off")


def _num(name: str, value: Any, *, low: float | None = None, integer: bool = False, allow_none: bool = False):
    if value is None and allow_none:
        return
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or (not integer and not math.isfinite(value)):
        raise ValueError(f"SampleSettings.{name} must be a finite {'int' if integer else 'number'}, got {value!r}")
    if low is not None and value < low:
        raise ValueError(f"SampleSettings.{name} must be >= {low}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class SampleSettings:
    """How to sample.

    Attributes:
        sampler: ``"ddpm"`` (ancestral, every training step by default) or ``"ddim"``
            (respaced, deterministic for ``eta = 0``).
        steps: denoising steps; ``None`` = all training steps for DDPM, 50 for DDIM.
            DDPM with fewer steps is respaced DDPM.
        eta: DDIM stochasticity (0 = deterministic).
        mode: ``"diffkfc"`` (the model sees the keyframes), ``"inpaint"`` (MDM-inp) or
            ``"grad"`` (MDM-grad): the Table 2 baselines on the same network, which then
            runs with keyframes dropped.
        kf_scale: keyframe classifier-free guidance ``s`` (paper 2.5; 1 = off).
        text_scale: text classifier-free guidance ``g`` (beyond the paper; 1 = off).
            Combined: ``x0 = x0(∅,∅) + g·(x0(C,∅) − x0(∅,∅)) + s·(x0(C,kf) − x0(C,∅))``.
        tg_scale: transition guidance ``r`` (paper 100; 0 = off).
        tg_mode: ``"x0"`` (gradient of Eq. 4 on the predicted x0, no backprop through the
            network), ``"exact"`` (autograd through the denoiser to ``x_t``) or ``"off"``.
        tg_steps: transition guidance acts on the last ``tg_steps`` denoising steps
            (``None`` = all).
        half_window: ``l`` of Eq. 4 (windows of ``2 l + 1`` frames).
        n_basis: ``m`` of Eq. 4 (low-frequency DCT bases kept).
        grad_scale: MDM-grad's scale on the keyframe reconstruction gradient.
        kf_guidance: world-space keyframe guidance on placed keyframes (beyond the paper,
            GMD/OmniControl style, :func:`diffkfc.sampling.guidance.world_keyframe_step`):
            the fraction of the Gauss–Newton step toward the keyframes' world joints taken
            on the predicted x0 at each guided step (0 = off, 1 = the whole linearised
            correction). Default: see ``docs/QUALITY.md`` for the measured sweep.
        kf_guidance_iters: guidance iterations per denoising step.
        kf_guidance_steps: world guidance acts on the last ``kf_guidance_steps`` steps
            (``None`` = all).
        kf_refine_iters: extra Gauss–Newton steps (scale 1) on the final x0, after the last step
            (15: on the shipped model at 5 % keyframes, 16 held-out crops, K-Err 0.071 m with
            5 and 0.020 m with 15, KS 16.5 and 17.5 m/s², ADE and FID unchanged).
        kf_guidance_smooth: the correction is solved for through a Gaussian blur over time of
            this many frames (σ), so a keyframe is reached by a smooth bump in the motion, not
            a jump at one frame (0 = no blur).
        paste_keyframes: write the given keyframe entries into the output (off by default,
            so K-Err measures the model). ``mode="inpaint"`` always pastes (it is inpainting).
        return_history: keep every step's guided ``pred_x0`` (on the CPU).
    """

    sampler: str = "ddpm"
    steps: int | None = None
    eta: float = 0.0
    mode: str = "diffkfc"
    kf_scale: float = 2.5
    text_scale: float = 1.0
    tg_scale: float = 100.0
    tg_mode: str = "x0"
    tg_steps: int | None = None
    half_window: int = 5
    n_basis: int = 4
    grad_scale: float = 100.0
    kf_guidance: float = 1.0
    kf_guidance_iters: int = 8
    kf_guidance_steps: int | None = None
    kf_refine_iters: int = 15
    kf_guidance_smooth: float = 3.0
    paste_keyframes: bool = False
    return_history: bool = False

    def __post_init__(self) -> None:
        for name, allowed in (("sampler", SAMPLERS), ("mode", MODES), ("tg_mode", TG_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"SampleSettings.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        _num("steps", self.steps, low=1, integer=True, allow_none=True)
        _num("tg_steps", self.tg_steps, low=0, integer=True, allow_none=True)
        _num("half_window", self.half_window, low=0, integer=True)
        _num("n_basis", self.n_basis, low=1, integer=True)
        _num("kf_guidance_iters", self.kf_guidance_iters, low=0, integer=True)
        _num("kf_refine_iters", self.kf_refine_iters, low=0, integer=True)
        _num("kf_guidance_steps", self.kf_guidance_steps, low=0, integer=True, allow_none=True)
        for name in ("eta", "kf_scale", "text_scale", "tg_scale", "grad_scale", "kf_guidance", "kf_guidance_smooth"):
            _num(name, getattr(self, name), low=0.0)
        for name in ("paste_keyframes", "return_history"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SampleSettings.{name} must be a bool, got {getattr(self, name)!r}")

    # ------------------------------------------------------------------ helpers
    @property
    def num_steps_or_default(self) -> int | None:
        """Steps to run (``None``: all training steps, DDPM only)."""
        if self.steps is not None:
            return self.steps
        return 50 if self.sampler == "ddim" else None

    @property
    def transition_guidance(self) -> bool:
        return self.mode == "diffkfc" and self.tg_mode != "off" and self.tg_scale > 0

    @property
    def world_guidance(self) -> bool:
        """World-space keyframe guidance acts (placed keyframes, ``diffkfc`` mode)."""
        return self.mode == "diffkfc" and (self.kf_guidance > 0 or self.kf_refine_iters > 0)

    def replace(self, **changes: Any) -> "SampleSettings":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SampleSettings":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"SampleSettings: unknown setting(s) {unknown}; known: {sorted(known)}")
        return cls(**data)


@dataclass(frozen=True, eq=False)
class SampleResult:
    """Output of :func:`diffkfc.sampling.sample`.

    Attributes:
        features: ``[B, N, D]`` normalised features (zeros on padding).
        features_raw: ``[B, N, D]`` de-normalised (``features · std + mean``; zeros on padding),
            or ``None`` when the sampler has no dataset statistics.
        lengths: ``[B]`` int64.
        history: per step, the guided ``pred_x0`` ``[B, N, D]`` on the CPU (``return_history``),
            else ``None``.
        timesteps: the timesteps run, descending.
    """

    features: torch.Tensor
    features_raw: torch.Tensor | None
    lengths: torch.Tensor
    history: list[torch.Tensor] | None = None
    timesteps: list[int] = field(default_factory=list)

    @property
    def pad_mask(self) -> torch.Tensor:
        n = self.features.shape[1]
        return torch.arange(n, device=self.lengths.device)[None] < self.lengths[:, None]
