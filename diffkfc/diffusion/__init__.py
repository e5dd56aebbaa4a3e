"""Diffusion: the cosine noise schedule and the DDPM / respaced-DDIM schedulers (training losses: :mod:`diffkfc.training.losses`)."""
from .schedule import NoiseSchedule, cosine_betas
from .schedulers import DDIMScheduler, DDPMScheduler, StepOutput, spaced_timesteps

__all__ = [
    "cosine_betas",
    "NoiseSchedule",
    "DDPMScheduler",
    "DDIMScheduler",
    "StepOutput",
    "spaced_timesteps",
]
