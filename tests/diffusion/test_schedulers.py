import pytest
import torch

from diffkfc.diffusion import DDIMScheduler, DDPMScheduler, NoiseSchedule, StepOutput, spaced_timesteps

SCHEDULE = NoiseSchedule(1000)


def _loop(sched, x0, generator, **step_kw):
    x = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
    for t in sched.timesteps:
        x = sched.step(x0, t, x, generator=generator, **step_kw).prev_sample
    return x


def test_timesteps():
    s = DDPMScheduler(SCHEDULE)
    assert s.timesteps.tolist() == list(range(999, -1, -1)) and s.timesteps.dtype == torch.int64
    d = DDIMScheduler(SCHEDULE)
    d.set_timesteps(50)
    ts = d.timesteps
    assert len(ts) == 50 and ts[0] == 999 and ts[-1] == 0 and bool((ts[:-1] > ts[1:]).all())
    diffs = (ts[:-1] - ts[1:]).tolist()
    assert max(diffs) - min(diffs) <= 1  # evenly spaced
    assert spaced_timesteps(1000, 1).tolist() == [999]
    with pytest.raises(ValueError, match="selected timesteps"):
        d.step(torch.zeros(1, 2), 998, torch.zeros(1, 2))
    with pytest.raises(ValueError, match="n must be"):
        d.set_timesteps(1001)


def test_ddpm_oracle_recovers_x0():
    x0 = torch.randn(2, 7, 3, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    out = _loop(DDPMScheduler(SCHEDULE), x0, g)
    torch.testing.assert_close(out, x0)  # the last step has Σ = 0 and μ = x0


def test_ddpm_step_is_posterior():
    s = DDPMScheduler(SCHEDULE)
    x0, xt = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    t = torch.tensor([999, 500, 1])
    z = torch.randn(3, 4, 2)
    out = s.step(x0, t, xt, noise=z)
    assert isinstance(out, StepOutput) and out.pred_x0 is x0
    mean, var, _ = SCHEDULE.posterior_mean_variance(x0, xt, t)
    torch.testing.assert_close(out.mean, mean)
    torch.testing.assert_close(out.variance, var)
    torch.testing.assert_close(out.prev_sample, mean + var.sqrt() * z)


def test_ddim_1000_steps_matches_ddpm_mean():
    ddpm, ddim1, ddim0 = DDPMScheduler(SCHEDULE), DDIMScheduler(SCHEDULE, eta=1.0), DDIMScheduler(SCHEDULE, eta=0.0)
    x0, eps = torch.randn(8, 50, 4, dtype=torch.float64), torch.randn(8, 50, 4, dtype=torch.float64)
    for t in (999, 900, 700, 500, 300, 100, 1, 0):
        xt = SCHEDULE.add_noise(x0, eps, torch.full((8,), t))
        a, b, c = ddpm.step(x0, t, xt), ddim1.step(x0, t, xt), ddim0.step(x0, t, xt)
        torch.testing.assert_close(b.mean, a.mean)  # eta = 1 is the DDPM posterior exactly
        torch.testing.assert_close(c.variance, a.variance)
        if 100 <= t <= 900:
            # eta = 0 differs from the DDPM mean by a small fraction of the step's noise std
            # (the clipped β at t = 999 and the last few steps are the exceptions)
            rms = float((c.mean - a.mean).square().mean().sqrt())
            assert rms < 0.1 * float(a.variance.sqrt().max())


def test_ddim_oracle_deterministic_and_exact():
    x0 = torch.randn(2, 5, 3, dtype=torch.float64)
    s = DDIMScheduler(SCHEDULE)
    s.set_timesteps(50)
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(3), dtype=x0.dtype)
    x = SCHEDULE.add_noise(x0, eps, torch.full((2,), 999))
    for t in s.timesteps:
        # with the oracle, every x_t stays √ᾱ_t x0 + √(1-ᾱ_t) ε for the initial ε (DDIM eq. 12 with eta 0)
        torch.testing.assert_close(x, SCHEDULE.add_noise(x0, eps, torch.full((2,), int(t))))
        x = s.step(x0, t, x).prev_sample
    torch.testing.assert_close(x, x0)


def test_generator_reproducible_and_mean_shift():
    x0 = torch.randn(2, 5, 3)
    s = DDPMScheduler(SCHEDULE)
    s.set_timesteps(20)

    def noisy(seed):  # stop before the last (noise-free) step
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(x0.shape, generator=g)
        for t in s.timesteps[:-1]:
            x = s.step(x0 * 0, t, x, generator=g).prev_sample
        return x

    a, b, c = noisy(7), noisy(7), noisy(8)
    assert torch.equal(a, b) and not torch.equal(a, c)
    xt, shift, z = torch.randn(2, 5, 3), torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    for sched in (s, DDIMScheduler(SCHEDULE, eta=0.5)):
        t = int(sched.timesteps[3])
        plain = sched.step(x0, t, xt, noise=z)
        moved = sched.step(x0, t, xt, noise=z, mean_shift=shift)
        torch.testing.assert_close(moved.mean, plain.mean + shift)
        torch.testing.assert_close(moved.prev_sample, plain.prev_sample + shift)


def test_per_sample_timesteps():
    s = DDPMScheduler(SCHEDULE)
    x0, xt, z = torch.randn(3, 4, 2), torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    both = s.step(x0, torch.tensor([10, 500, 0]), xt, noise=z).prev_sample
    for i, t in enumerate((10, 500, 0)):
        one = s.step(x0[i:i + 1], t, xt[i:i + 1], noise=z[i:i + 1]).prev_sample
        torch.testing.assert_close(both[i:i + 1], one)


def test_respaced_ddpm_oracle():
    x0 = torch.randn(2, 4, 3, dtype=torch.float64)
    s = DDPMScheduler(SCHEDULE)
    s.set_timesteps(25)
    torch.testing.assert_close(_loop(s, x0, torch.Generator().manual_seed(1)), x0)


@pytest.mark.parametrize("make", [lambda: DDPMScheduler(SCHEDULE), lambda: DDIMScheduler(SCHEDULE, eta=0.0),
                                  lambda: DDIMScheduler(SCHEDULE, eta=0.7)])
def test_int_step_equals_tensor_step(make):
    """An int ``t`` uses host floats (no device tensor, no sync); a ``[B]`` tensor gathers
    from the device table: the same step either way."""
    s = make()
    s.set_timesteps(20)
    x0, xt, z = torch.randn(3, 4, 2), torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    for t in s.timesteps.tolist():
        a = s.step(x0, t, xt, noise=z)
        b = s.step(x0, torch.full((3,), t), xt, noise=z)
        torch.testing.assert_close(a.prev_sample, b.prev_sample, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(a.variance, b.variance)
        assert a.variance.shape == (3, 1, 1)
    with pytest.raises(ValueError, match="selected timesteps"):
        s.step(x0, 3, xt)


def test_scheduler_add_noise_is_the_schedules():
    s = DDIMScheduler(SCHEDULE)
    x0, eps = torch.randn(4, 5, 3), torch.randn(4, 5, 3)
    t = torch.tensor([0, 10, 500, 999])
    torch.testing.assert_close(s.add_noise(x0, eps, t), SCHEDULE.add_noise(x0, eps, t))
    one = s.add_noise(x0, eps, 500)  # an int: Python-float coefficients
    torch.testing.assert_close(one, SCHEDULE.add_noise(x0, eps, torch.full((4,), 500)))
    with pytest.raises(ValueError, match="lie in"):
        s.add_noise(x0, eps, 1000)
