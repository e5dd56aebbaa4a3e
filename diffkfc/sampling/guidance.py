"""Guidance at sampling time: classifier-free passes, transition guidance, MDM-grad.

Classifier-free guidance (paper "Classifier-free Guidance", extended with a text scale).
With ``C`` the text, ``kf`` the keyframes and ``∅`` a dropped condition::

    x0 = x0(∅,∅) + g·(x0(C,∅) − x0(∅,∅)) + s·(x0(C,kf) − x0(C,∅))

``g = 1`` gives the paper's ``x0(C,∅) + s·(x0(C,kf) − x0(C,∅))``; ``s = g = 1`` gives the
conditional model ``x0(C,kf)`` and then only that pass runs. The passes a setting needs
(:func:`plan_passes`) are stacked along the batch and run in ONE ``denoise`` call per step.

Transition guidance (paper Eq. 4–5). Eq. 5 is written ``μ̂ = μ + r·Σ·∇L``; ``L`` (Eq. 4)
is a loss to be *lowered*, so we step against its gradient::

    mean_shift = −r · Σ_t · ∇_{x_t} L(x̂0)

``tg_mode="exact"``: ``∇_{x_t} L`` by autograd through the denoiser (and the guidance
combination). ``tg_mode="x0"``: no backprop through the network; the gradient of ``L``
on the predicted ``x̂0`` is carried to the mean through the scheduler's own ``x̂0``
coefficient, ``mean_shift = −r · Σ_t · (∂μ/∂x̂0) · ∇_{x̂0} L`` (the shift of μ that moving
``x̂0`` by ``−r·Σ_t·∇L`` would cause). ``∂μ/∂x̂0`` is :func:`x0_mean_coef`: for DDPM the
posterior coefficient ``β_t √ᾱ_{t−1} / (1 − ᾱ_t)``; for DDIM
``√ᾱ_prev − √(1 − ᾱ_prev − σ²) · √(ᾱ_t / (1 − ᾱ_t))``. ``Σ_t`` is the scheduler's step
variance (for DDIM with ``eta = 0``, the DDPM posterior variance of the respaced step), so
at the last step (``Σ = 0``) nothing moves. Only whole keyframe frames enter Eq. 4 (a
per-feature mask, as in body-part editing, has no transitions to smooth).

MDM-grad (Table 2): the same shift with the keyframe reconstruction error
``Σ_{given entries} (x̂0 − kf)² / #given`` in place of ``L`` and ``grad_scale`` in place
of ``r``, always in the ``x0`` form, with the network run without keyframes.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

from .. import ops
from .settings import SampleSettings

__all__ = ["PASS_CK", "PASS_C0", "PASS_00", "plan_passes", "combine", "keyframe_targets",
           "transition_loss", "reconstruction_loss", "x0_mean_coef", "step_variance"]

PASS_CK, PASS_C0, PASS_00 = "C,kf", "C,0", "0,0"


def plan_passes(settings: SampleSettings, has_keyframes: bool) -> tuple[str, ...]:
    """The conditions the guided prediction needs, conditional first.

    In ``inpaint``/``grad`` mode, and without keyframes, the model never sees keyframes, so
    ``x0(C,kf) = x0(C,∅)`` and ``s`` has no effect.
    """
    use_kf = has_keyframes and settings.mode == "diffkfc"
    passes = [PASS_CK if use_kf else PASS_C0]
    if use_kf and (settings.kf_scale != 1.0 or settings.text_scale != 1.0):
        passes.append(PASS_C0)
    if settings.text_scale != 1.0:
        passes.append(PASS_00)
    return tuple(passes)


def combine(preds: dict[str, torch.Tensor], settings: SampleSettings) -> torch.Tensor:
    """The guided ``x0`` from the per-condition predictions (formula in the module doc)."""
    s, g = float(settings.kf_scale), float(settings.text_scale)
    if PASS_CK in preds and PASS_C0 in preds:
        kf_term = s * (preds[PASS_CK] - preds[PASS_C0])
    else:
        kf_term = None
    base = preds[PASS_C0] if PASS_C0 in preds else preds[PASS_CK]
    if PASS_00 in preds:
        base = preds[PASS_00] + g * (preds[PASS_C0] - preds[PASS_00])
    return base if kf_term is None else base + kf_term


def keyframe_targets(feature_mask: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole keyframe frames as ``(key_idx [B, K] (-1 none), key_val [B, K, D])`` for Eq. 4."""
    full = feature_mask.all(-1)
    b, n = full.shape
    k = int(full.sum(-1).max()) if full.numel() else 0
    pos = torch.arange(n, device=full.device).expand(b, n)
    idx = torch.where(full, pos, torch.full_like(pos, n)).sort(-1).values[:, :k]
    ok = idx < n
    safe = torch.where(ok, idx, torch.zeros_like(idx))
    val = torch.gather(values, 1, safe[..., None].expand(b, k, values.shape[-1]))
    val = torch.where(ok[..., None], val, torch.zeros((), dtype=val.dtype, device=val.device))
    return torch.where(ok, idx, torch.full_like(idx, -1)), val


def transition_loss(x0: torch.Tensor, key_idx: torch.Tensor, key_val: torch.Tensor, lengths: torch.Tensor,
                    settings: SampleSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4 per row ``[B]`` and its gradient on ``x0`` (``ops.dct_smoothness``)."""
    return ops.dct_smoothness(x0, key_idx, key_val.to(x0.dtype), settings.half_window, settings.n_basis, lengths)


def reconstruction_loss(x0: torch.Tensor, feature_mask: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MDM-grad's keyframe error ``Σ_given (x0 − kf)² / #given`` per row and its gradient on x0."""
    m = feature_mask.to(x0.dtype)
    count = m.flatten(1).sum(-1).clamp_min(1.0)
    diff = (x0 - torch.where(feature_mask, values.to(x0.dtype), x0)) * m
    loss = diff.pow(2).flatten(1).sum(-1) / count
    grad = 2.0 * diff / count[:, None, None]
    return loss, grad


def _acp(alphas_cumprod: torch.Tensor, t: int) -> float:
    return 1.0 if t < 0 else float(alphas_cumprod[t])


def step_variance(alphas_cumprod: torch.Tensor, t: int, t_prev: int) -> float:
    """``Σ`` of Eq. 5 for the step ``t → t_prev``: the DDPM posterior variance of that step,
    ``(1 − ᾱ_prev) / (1 − ᾱ_t) · (1 − ᾱ_t / ᾱ_prev)`` (0 at the last step)."""
    a_t, a_p = _acp(alphas_cumprod, t), _acp(alphas_cumprod, t_prev)
    return (1.0 - a_p) / (1.0 - a_t) * (1.0 - a_t / a_p)


def x0_mean_coef(alphas_cumprod: torch.Tensor, t: int, t_prev: int, sampler: str, eta: float = 0.0) -> float:
    """``∂μ/∂x̂0`` of the step ``t → t_prev`` (μ is affine in x̂0 for both samplers)."""
    a_t, a_p = _acp(alphas_cumprod, t), _acp(alphas_cumprod, t_prev)
    if sampler == "ddpm":
        beta = 1.0 - a_t / a_p
        return math.sqrt(a_p) * beta / (1.0 - a_t)
    sigma2 = eta ** 2 * step_variance(alphas_cumprod, t, t_prev)
    return math.sqrt(a_p) - math.sqrt(max(1.0 - a_p - sigma2, 0.0)) * math.sqrt(a_t / (1.0 - a_t))


def guided_step_indices(n_steps: int, tg_steps: int | None) -> Sequence[bool]:
    """Per step index (0 = first, noisiest): whether transition guidance acts there."""
    k = n_steps if tg_steps is None else min(tg_steps, n_steps)
    return [i >= n_steps - k for i in range(n_steps)]
