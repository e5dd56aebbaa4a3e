"""Noise schedule of the forward process (paper Eq. 1), in float64 buffers.

Indexing follows MDM / improved-diffusion: steps ``t = 0 … T-1``; ``t = 0`` is the first
noising step (``ᾱ_0 = 1 - β_0 ≈ 1``) and ``t = T-1`` the last (``ᾱ_{T-1} ≈ 0``).
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["cosine_betas", "NoiseSchedule", "gather"]


def cosine_betas(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """Cosine schedule of Nichol & Dhariwal (2021), Eq. 17, as used by MDM.

    ``ᾱ(t) = cos²(((t/T) + s) / (1 + s) · π/2)``, ``β_t = min(1 - ᾱ(t+1)/ᾱ(t), max_beta)``.
    Returns float64 ``[T]``.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"cosine_betas: num_steps must be a positive int, got {num_steps!r}")
    t = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    alpha_bar = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=max_beta)


def gather(buf: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``buf[t]`` shaped ``[B, 1, …, 1]`` to broadcast against ``like``, in ``like``'s dtype and device."""
    out = buf.to(like.device)[t.to(like.device)]
    return out.to(like.dtype).view(-1, *([1] * (like.dim() - 1)))


class NoiseSchedule(nn.Module):
    """β schedule and every derived quantity, float64 buffers (move with ``.to(device)``).

    Buffers (``[T]``): ``betas``, ``alphas``, ``alphas_cumprod`` (ᾱ_t),
    ``alphas_cumprod_prev`` (ᾱ_{t-1}, 1 at t = 0), ``sqrt_alphas_cumprod``,
    ``sqrt_one_minus_alphas_cumprod``, ``posterior_variance`` (β̃_t, DDPM Eq. 7),
    ``posterior_log_variance_clipped``, ``posterior_mean_coef1`` / ``coef2`` (the
    coefficients of x0 and x_t in μ̃_t, DDPM Eq. 7).

    Args:
        num_steps: ``T`` (paper: 1000).
        betas: custom ``[T]`` betas instead of the cosine schedule.
    """

    def __init__(self, num_steps: int = 1000, *, betas: torch.Tensor | None = None) -> None:
        super().__init__()
        betas = cosine_betas(num_steps) if betas is None else torch.as_tensor(betas, dtype=torch.float64)
        if betas.dim() != 1 or betas.numel() != num_steps:
            raise ValueError(f"NoiseSchedule: betas must be [num_steps={num_steps}], got {tuple(betas.shape)}")
        if bool(((betas <= 0) | (betas >= 1)).any()):
            raise ValueError("NoiseSchedule: betas must lie in (0, 1)")
        self.num_steps = int(num_steps)
        alphas = 1.0 - betas
        ac = torch.cumprod(alphas, 0)
        ac_prev = torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
        post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
        bufs = {
            "betas": betas,
            "alphas": alphas,
            "alphas_cumprod": ac,
            "alphas_cumprod_prev": ac_prev,
            "sqrt_alphas_cumprod": ac.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - ac).sqrt(),
            "posterior_variance": post_var,
            # log β̃ with β̃_0 = 0 replaced by β̃_1 (improved-diffusion)
            "posterior_log_variance_clipped": torch.log(torch.cat([post_var[1:2], post_var[1:]])),
            "posterior_mean_coef1": betas * ac_prev.sqrt() / (1.0 - ac),
            "posterior_mean_coef2": (1.0 - ac_prev) * alphas.sqrt() / (1.0 - ac),
        }
        for name, value in bufs.items():
            self.register_buffer(name, value, persistent=False)

    def __len__(self) -> int:
        return self.num_steps

    def extra_repr(self) -> str:
        return f"num_steps={self.num_steps}"

    def _check_t(self, t: torch.Tensor, b: int, values: bool = True) -> torch.Tensor:
        """``t`` as ``[B]``; its values are checked when it lives on the CPU and ``values``
        (a tensor on another device is not read back: no host sync per training step)."""
        t = torch.as_tensor(t)
        if t.dtype.is_floating_point or t.dtype == torch.bool:
            raise TypeError(f"t must be an integer tensor, got {t.dtype}")
        if t.dim() == 0:
            t = t.expand(b)
        if t.shape != (b,):
            raise ValueError(f"t must be [B] = [{b}], got {tuple(t.shape)}")
        if values and t.device.type == "cpu" and not torch.compiler.is_compiling() and bool(((t < 0) | (t >= self.num_steps)).any()):
            raise ValueError(f"t must lie in [0, {self.num_steps}), got {t.tolist()}")
        return t

    def _host(self, name: str) -> list[float]:
        cache = self.__dict__.setdefault("_host_tables", {})
        if name not in cache:
            cache[name] = getattr(self, name).detach().to("cpu", torch.float64).tolist()
        return cache[name]

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: "int | torch.Tensor", *,
                  check_values: bool = True) -> torch.Tensor:
        """q(x_t | x_0) in closed form: ``x_t = √ᾱ_t x0 + √(1-ᾱ_t) ε`` (DDPM Eq. 4).

        ``t``: ``[B]`` integer tensor, or one int for the whole batch (then the coefficients
        are Python floats: nothing moves to the device). The one implementation of
        ``q_sample`` (the schedulers' ``add_noise`` and the inpainting sampler call it).
        ``check_values=False``: ``t``'s values were checked (or drawn in range) before: the
        training step's forward process reads nothing back.
        """
        if noise.shape != x0.shape:
            raise ValueError(f"add_noise: noise must have x0's shape {tuple(x0.shape)}, got {tuple(noise.shape)}")
        if isinstance(t, int) and not isinstance(t, bool):
            if not 0 <= t < self.num_steps:
                raise ValueError(f"t must lie in [0, {self.num_steps}), got {t}")
            return self._host("sqrt_alphas_cumprod")[t] * x0 + self._host("sqrt_one_minus_alphas_cumprod")[t] * noise
        t = self._check_t(t, x0.shape[0], values=check_values)
        return gather(self.sqrt_alphas_cumprod, t, x0) * x0 + gather(self.sqrt_one_minus_alphas_cumprod, t, x0) * noise

    def posterior_mean_variance(
        self, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q(x_{t-1} | x_t, x_0) = N(μ̃_t, β̃_t I) (DDPM Eq. 6–7): ``(mean, variance, log_variance_clipped)``.

        ``mean`` has x0's shape; ``variance`` and ``log_variance`` are ``[B, 1, …, 1]``.
        """
        t = self._check_t(t, x0.shape[0])
        mean = gather(self.posterior_mean_coef1, t, x0) * x0 + gather(self.posterior_mean_coef2, t, x0) * x_t
        return mean, gather(self.posterior_variance, t, x0), gather(self.posterior_log_variance_clipped, t, x0)

    def predict_eps(self, x_t: torch.Tensor, x0: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """ε implied by ``x0`` at ``x_t``: ``(x_t - √ᾱ_t x0) / √(1-ᾱ_t)``."""
        t = self._check_t(t, x_t.shape[0])
        return (x_t - gather(self.sqrt_alphas_cumprod, t, x_t) * x0) / gather(self.sqrt_one_minus_alphas_cumprod, t, x_t)
