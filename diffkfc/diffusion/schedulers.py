"""Reverse-process schedulers for an x0-predicting model (STYLE item 10).

``scheduler.set_timesteps(n)`` picks ``n`` steps evenly spaced over ``[0, T-1]``
(``round(linspace(0, T-1, n))``; ``n = T`` is every step) and ``scheduler.timesteps``
lists them in descending order. ``scheduler.step(x0_pred, t, x_t)`` goes from step
``t`` to the previous selected step ``t'`` (``t' = -1`` after the last, with
``ᾱ_{-1} = 1``). Respacing follows improved-diffusion: the respaced chain uses
``ᾱ`` at the selected steps, ``β̂_t = 1 - ᾱ_t / ᾱ_{t'}``.

The model never runs the loop; the sampler does::

    sched.set_timesteps(50)
    x = torch.randn(shape, generator=g)
    for t in sched.timesteps:
        x0 = model(x, t.expand(B), ...)
        x = sched.step(x0, t, x, generator=g).prev_sample
"""
from __future__ import annotations

import torch

from .schedule import NoiseSchedule

__all__ = ["StepOutput", "DDPMScheduler", "DDIMScheduler", "spaced_timesteps"]


class StepOutput:
    """One reverse step.

    Attributes:
        prev_sample: ``x_{t'}``, sampled.
        pred_x0: the model's x0 (as given).
        mean: the step's mean (after ``mean_shift``), ``prev_sample = mean + √Σ_noise · z``.
        variance: ``Σ_t``, ``[B, 1, …, 1]`` — the posterior variance ``β̃`` of this
            (respaced) step; the scale of transition guidance (Eq. 5). Made when first read
            (at batch 1 a sampling step is made of small kernels, and the sampler takes
            the variance from the host schedule).
    """

    __slots__ = ("prev_sample", "pred_x0", "mean", "_variance")

    def __init__(self, prev_sample: torch.Tensor, pred_x0: torch.Tensor, mean: torch.Tensor, variance) -> None:
        self.prev_sample, self.pred_x0, self.mean = prev_sample, pred_x0, mean
        self._variance = variance  # a tensor, or a function making it

    @property
    def variance(self) -> torch.Tensor:
        if callable(self._variance):
            self._variance = self._variance()
        return self._variance


def _combine(a: "float | torch.Tensor", x: torch.Tensor, b: "float | torch.Tensor", y: torch.Tensor) -> torch.Tensor:
    """``a x + b y``: two kernels for host coefficients, three for per-row tensors."""
    if isinstance(a, float) and isinstance(b, float):
        return torch.add(x * a, y, alpha=b)
    return a * x + b * y


def spaced_timesteps(num_train_steps: int, n: int) -> torch.Tensor:
    """``n`` distinct steps evenly spaced over ``[0, T-1]``, ascending, int64 (ends included)."""
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= num_train_steps:
        raise ValueError(f"set_timesteps: n must be an int in [1, {num_train_steps}], got {n!r}")
    if n == 1:
        return torch.tensor([num_train_steps - 1], dtype=torch.long)
    steps = torch.linspace(0, num_train_steps - 1, n, dtype=torch.float64).round().long()
    return torch.unique(steps)  # strictly increasing for n <= T


class _Scheduler:
    def __init__(self, schedule: NoiseSchedule) -> None:
        if not isinstance(schedule, NoiseSchedule):
            raise TypeError(f"{type(self).__name__}: schedule must be a NoiseSchedule, got {type(schedule).__name__}")
        self.schedule = schedule
        self.num_train_steps = schedule.num_steps
        self.set_timesteps(schedule.num_steps)

    def set_timesteps(self, n: int, device: torch.device | str | None = None) -> None:
        """Select ``n`` evenly spaced steps; build the respaced coefficient tables (float64)."""
        T = self.num_train_steps
        steps = spaced_timesteps(T, n)
        ac = self.schedule.alphas_cumprod.detach().to("cpu", torch.float64)
        ab_t = ac[steps]
        ab_prev = torch.cat([torch.ones(1, dtype=torch.float64), ab_t[:-1]])
        beta = 1.0 - ab_t / ab_prev  # β̂ of the respaced chain
        tables = {
            "alpha_bar": ab_t,
            "alpha_bar_prev": ab_prev,
            "posterior_variance": beta * (1.0 - ab_prev) / (1.0 - ab_t),
            "coef_x0": ab_prev.sqrt() * beta / (1.0 - ab_t),
            "coef_xt": (1.0 - beta).sqrt() * (1.0 - ab_prev) / (1.0 - ab_t),
        }
        # dense [T] tables indexed by the step itself (NaN off the selected steps)
        self._tables = {}
        for name, vals in tables.items():
            dense = torch.full((T,), float("nan"), dtype=torch.float64)
            dense[steps] = vals
            self._tables[name] = dense
        prev = torch.full((T,), -2, dtype=torch.long)
        prev[steps] = torch.cat([torch.tensor([-1]), steps[:-1]])
        self._prev = prev
        self._selected = torch.zeros(T, dtype=torch.bool)
        self._selected[steps] = True
        self.timesteps = steps.flip(0).to(device) if device is not None else steps.flip(0)
        self.num_inference_steps = int(steps.numel())
        # host copies (Python floats) for an int ``t``: no tensor, no transfer, no sync
        self._host = {name: table.tolist() for name, table in self._tables.items()}
        self._host_selected = self._selected.tolist()
        self._device_cache: dict = {}

    def _add_table(self, name: str, dense: torch.Tensor) -> None:
        self._tables[name] = dense
        self._host[name] = dense.tolist()

    def previous_timestep(self, t: int) -> int:
        """The step after ``t`` in the reverse chain (``-1`` after the last)."""
        return int(self._prev[int(t)])

    def _coef(self, name: str, t: "int | torch.Tensor", like: torch.Tensor) -> "float | torch.Tensor":
        """The ``name`` coefficient at ``t``: a Python float for an int ``t`` (nothing moves to
        the device), else ``[B, 1, …, 1]`` gathered from a table kept on ``like``'s device and
        dtype (no host sync: a graph-capturable step)."""
        if isinstance(t, int):
            return self._host[name][t]
        key = (name, like.device, like.dtype)
        table = self._device_cache.get(key)
        if table is None:
            table = self._device_cache[key] = self._tables[name].to(like.device).to(like.dtype)
        return table[t].view(-1, *([1] * (like.dim() - 1)))

    def _variance(self, t: "int | torch.Tensor", like: torch.Tensor) -> torch.Tensor:
        var = self._coef("posterior_variance", t, like)
        if isinstance(var, float):
            return torch.full((like.shape[0],) + (1,) * (like.dim() - 1), var, dtype=like.dtype, device=like.device)
        return var

    def _check(self, model_output, t, sample) -> "int | torch.Tensor":
        """``t`` as an int (a Python int, or a 0-d CPU tensor) or a ``[B]`` int64 tensor on
        ``sample``'s device. Ints and CPU tensors are checked against the selected steps;
        a tensor already on another device is not read back (that would be a host sync in
        the loop: check such steps once, before it)."""
        if not isinstance(sample, torch.Tensor) or not isinstance(model_output, torch.Tensor):
            raise TypeError("step: model_output and sample must be tensors")
        if model_output.shape != sample.shape:
            raise ValueError(f"step: model_output {tuple(model_output.shape)} and sample {tuple(sample.shape)} differ")
        if isinstance(t, torch.Tensor) and t.dim() == 0 and t.device.type == "cpu" and not (
                t.dtype.is_floating_point or t.dtype == torch.bool) and not torch.compiler.is_compiling():
            t = int(t)
        if isinstance(t, bool) or isinstance(t, float):
            raise TypeError(f"step: t must be an int or an integer tensor, got {type(t).__name__}")
        if isinstance(t, int):
            if not (0 <= t < self.num_train_steps and self._host_selected[t]):
                raise ValueError(f"step: t = {[t]} not among the {self.num_inference_steps} selected timesteps "
                                 "(call set_timesteps first)")
            return t
        t = torch.as_tensor(t)
        if t.dtype.is_floating_point or t.dtype == torch.bool:
            raise TypeError(f"step: t must be an int or an integer tensor, got {t.dtype}")
        b = sample.shape[0]
        if t.dim() == 0:
            t = t.expand(b)
        if t.shape != (b,):
            raise ValueError(f"step: t must be a scalar or [B] = [{b}], got {tuple(t.shape)}")
        t = t.long()
        if t.device.type == "cpu" and not torch.compiler.is_compiling():
            if bool(((t < 0) | (t >= self.num_train_steps)).any()) or not bool(self._selected[t].all()):
                raise ValueError(
                    f"step: t = {sorted(set(t.tolist()))} not among the {self.num_inference_steps} selected timesteps "
                    "(call set_timesteps first)"
                )
        return t.to(sample.device)

    def add_noise(self, original_samples: torch.Tensor, noise: torch.Tensor,
                  timesteps: "int | torch.Tensor") -> torch.Tensor:
        """q(x_t | x_0) (DDPM Eq. 4), diffusers' signature: :meth:`NoiseSchedule.add_noise`
        of this scheduler's schedule (training steps ``t``, any of ``[0, T)``)."""
        return self.schedule.add_noise(original_samples, noise, timesteps)

    @staticmethod
    def _noise(sample: torch.Tensor, generator: torch.Generator | None, noise: torch.Tensor | None) -> torch.Tensor:
        if noise is not None:
            if noise.shape != sample.shape:
                raise ValueError(f"step: noise must have sample's shape {tuple(sample.shape)}")
            return noise.to(sample)
        gen_device = generator.device if generator is not None else sample.device
        z = torch.randn(sample.shape, generator=generator, device=gen_device, dtype=sample.dtype)
        return z.to(sample.device)

    def _finish(self, mean, variance, noise_std, model_output, sample, generator, mean_shift, noise) -> StepOutput:
        if mean_shift is not None:
            mean = mean + mean_shift  # Eq. 5: μ̂ = μ + r Σ ∇L_tr, the caller passes r·Σ·∇
        if noise_std is None:  # deterministic step (DDIM, eta = 0): draw nothing
            prev = mean
        elif isinstance(noise_std, float):
            prev = torch.add(mean, self._noise(sample, generator, noise), alpha=noise_std)
        else:
            prev = mean + noise_std * self._noise(sample, generator, noise)
        return StepOutput(prev_sample=prev, pred_x0=model_output, mean=mean, variance=variance)


class DDPMScheduler(_Scheduler):
    """Ancestral DDPM sampling with the fixed-small variance Σ_t = β̃_t (Ho et al. 2020; MDM).

    Over all ``T`` steps this is the paper's sampler (Eq. 2); with ``set_timesteps(n < T)``
    it samples the respaced chain of improved-diffusion.
    """

    def set_timesteps(self, n: int, device: torch.device | str | None = None) -> None:
        super().set_timesteps(n, device)
        self._add_table("posterior_std", self._tables["posterior_variance"].sqrt())

    def step(self, model_output: torch.Tensor, t, sample: torch.Tensor, *, generator: torch.Generator | None = None,
             mean_shift: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> StepOutput:
        """``x_t → x_{t'}`` given the predicted x0 ``model_output``.

        Posterior q(x_{t'} | x_t, x̂0) (DDPM Eq. 6–7, paper Eq. 2 with the x0 model):
        ``μ = (√ᾱ_{t'} β̂_t / (1-ᾱ_t)) x̂0 + (√(1-β̂_t) (1-ᾱ_{t'}) / (1-ᾱ_t)) x_t``,
        ``Σ = β̂_t (1-ᾱ_{t'}) / (1-ᾱ_t)`` (0 at the last step), ``x_{t'} = μ + √Σ z``.

        Args:
            generator: source of ``z`` (reproducible sampling); its device is used to
                draw, then ``z`` moves to ``sample``'s device.
            mean_shift: added to ``μ`` before the noise (transition guidance, Eq. 5).
            noise: explicit ``z`` instead of drawing it.
        """
        t = self._check(model_output, t, sample)
        x0 = model_output
        mean = _combine(self._coef("coef_x0", t, sample), x0, self._coef("coef_xt", t, sample), sample)
        std = self._coef("posterior_std", t, sample)
        return self._finish(mean, lambda: self._variance(t, sample), std, model_output, sample, generator,
                            mean_shift, noise)


class DDIMScheduler(_Scheduler):
    """DDIM (Song et al. 2021) on the respaced steps, ``eta`` = 0 deterministic, 1 = DDPM-like.

    ``StepOutput.variance`` is the posterior variance β̃ of the respaced step for every
    ``eta`` (the guidance scale of Eq. 5); the noise actually added has variance
    ``σ² = eta² · β̃``.
    """

    def __init__(self, schedule: NoiseSchedule, *, eta: float = 0.0) -> None:
        if not 0.0 <= float(eta) <= 1.0:
            raise ValueError(f"DDIMScheduler: eta must lie in [0, 1], got {eta}")
        self.eta = float(eta)
        super().__init__(schedule)

    def set_timesteps(self, n: int, device: torch.device | str | None = None) -> None:
        super().set_timesteps(n, device)
        ab, ab_prev, var = (self._tables[k] for k in ("alpha_bar", "alpha_bar_prev", "posterior_variance"))
        sigma2 = (self.eta ** 2) * var
        self._add_table("sqrt_alpha_bar", ab.sqrt())
        self._add_table("sqrt_one_minus_alpha_bar", (1.0 - ab).sqrt())
        self._add_table("sqrt_alpha_bar_prev", ab_prev.sqrt())
        self._add_table("ddim_eps_coef", (1.0 - ab_prev - sigma2).clamp(min=0.0).sqrt())
        self._add_table("ddim_std", sigma2.sqrt())

    def step(self, model_output: torch.Tensor, t, sample: torch.Tensor, *, generator: torch.Generator | None = None,
             mean_shift: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> StepOutput:
        """``x_t → x_{t'}`` by DDIM Eq. 12:

        ``ε̂ = (x_t - √ᾱ_t x̂0) / √(1-ᾱ_t)``,
        ``σ² = eta² (1-ᾱ_{t'})/(1-ᾱ_t) (1 - ᾱ_t/ᾱ_{t'})`` (DDIM Eq. 16),
        ``μ = √ᾱ_{t'} x̂0 + √(1-ᾱ_{t'}-σ²) ε̂``, ``x_{t'} = μ + σ z``.
        Arguments as :meth:`DDPMScheduler.step`.
        """
        t = self._check(model_output, t, sample)
        x0 = model_output
        sab, s1m = self._coef("sqrt_alpha_bar", t, sample), self._coef("sqrt_one_minus_alpha_bar", t, sample)
        sabp, ce = self._coef("sqrt_alpha_bar_prev", t, sample), self._coef("ddim_eps_coef", t, sample)
        if isinstance(sab, float):  # host coefficients: μ = (√ᾱ_{t'} − c √ᾱ_t / √(1−ᾱ_t)) x̂0 + c / √(1−ᾱ_t) x_t
            mean = _combine(sabp - ce * sab / s1m, x0, ce / s1m, sample)
        else:
            eps = (sample - sab * x0) / s1m
            mean = sabp * x0 + ce * eps
        std = self._coef("ddim_std", t, sample) if self.eta > 0 else None
        return self._finish(mean, lambda: self._variance(t, sample), std, model_output, sample, generator,
                            mean_shift, noise)
