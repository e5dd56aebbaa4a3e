import math

import numpy as np
import pytest
import torch

from diffkfc.diffusion import NoiseSchedule, cosine_betas


def test_cosine_betas_match_closed_form():
    T = 1000
    f = lambda t: math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    want = np.array([min(1 - f(i + 1) / f(i), 0.999) for i in range(T)])
    got = cosine_betas(T)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_schedule_values():
    s = NoiseSchedule(1000)
    ac = s.alphas_cumprod
    assert all(getattr(s, n).dtype == torch.float64 for n in ("betas", "alphas_cumprod", "posterior_variance"))
    assert len(s) == 1000 and ac.shape == (1000,)
    assert bool((ac[1:] < ac[:-1]).all())  # strictly decreasing
    assert 0.9999 < float(ac[0]) < 1.0
    assert float(ac[-1]) < 1e-8
    assert float(s.posterior_variance[0]) == 0.0
    assert bool((s.posterior_variance[1:] > 0).all()) and bool((s.posterior_variance <= s.betas).all())


def test_add_noise():
    s = NoiseSchedule(1000)
    x0, eps = torch.randn(3, 5, 4), torch.randn(3, 5, 4)
    t = torch.tensor([0, 500, 999])
    out = s.add_noise(x0, eps, t)
    ac = s.alphas_cumprod[t].float()[:, None, None]
    torch.testing.assert_close(out, ac.sqrt() * x0 + (1 - ac).sqrt() * eps)
    torch.testing.assert_close(s.predict_eps(out, x0, t), eps, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"\[0, 1000\)"):
        s.add_noise(x0, eps, torch.tensor([0, 1, 1000]))


def test_posterior_is_bayes():
    """μ̃, β̃ of q(x_{t-1} | x_t, x0) from the product of the two Gaussians (independent formula)."""
    s = NoiseSchedule(1000)
    x0, xt = torch.randn(4, 3, 2, dtype=torch.float64), torch.randn(4, 3, 2, dtype=torch.float64)
    t = torch.tensor([1, 10, 400, 999])
    mean, var, logvar = s.posterior_mean_variance(x0, xt, t)
    a, b, ab_prev = s.alphas[t], s.betas[t], s.alphas_cumprod_prev[t]
    prec = a / b + 1 / (1 - ab_prev)
    want_var = (1 / prec)[:, None, None]
    want_mean = want_var * ((a.sqrt() / b)[:, None, None] * xt + (ab_prev.sqrt() / (1 - ab_prev))[:, None, None] * x0)
    torch.testing.assert_close(var, want_var)
    torch.testing.assert_close(mean, want_mean)
    torch.testing.assert_close(logvar, want_var.log())
