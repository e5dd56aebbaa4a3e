"""Diffusion: the cosine noise schedule, DDPM / respaced-DDIM schedulers, training losses."""
from .losses import LossWeights, kinematic_losses, masked_mse, training_loss
from .schedule import NoiseSchedule, cosine_betas
from .schedulers import DDIMScheduler, DDPMScheduler, StepOutput, spaced_timesteps

__all__ = [
    "cosine_betas",
    "NoiseSchedule",
    "DDPMScheduler",
    "DDIMScheduler",
    "StepOutput",
    "spaced_timesteps",
    "LossWeights",
    "training_loss",
    "kinematic_losses",
    "masked_mse",
]
