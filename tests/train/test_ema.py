"""EMA: the per-step formula with warm-up, folding every k steps, exact resume."""
from __future__ import annotations

import pytest
import torch

from diffkfc.training.ema import EMA


def _net():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.LayerNorm(7), torch.nn.Linear(7, 3))
    net.register_buffer("count", torch.zeros(2))
    return net


def _move(net, step):
    with torch.no_grad():
        for i, p in enumerate(net.parameters()):
            p.add_(torch.sin(torch.arange(p.numel(), dtype=p.dtype).view_as(p) + 0.1 * step + i))
        net.count.fill_(step)


def test_every_step_matches_the_formula():
    net = _net()
    ema = EMA(net, decay=0.9, warmup=True)
    ref = {n: p.detach().clone() for n, p in net.named_parameters()}
    for t in range(6):
        _move(net, t)
        ema.update(net)
        d = min(0.9, (1 + t) / (10 + t))
        for n, p in net.named_parameters():
            ref[n] = d * ref[n] + (1 - d) * p.detach()
    for n, v in ref.items():
        torch.testing.assert_close(ema.shadow[n], v, rtol=1e-6, atol=1e-6)
    assert torch.equal(ema.shadow["count"], net.count) and ema.num_updates == ema.num_steps == 6


def test_folding_every_k_steps_is_the_same_average_for_weights_that_hold_within_k():
    """Weights that change only every k steps: folding k steps at once (the product of their
    decays) equals the per-step EMA; between folds the shadow does not move."""
    a, b = _net(), _net()
    every_step, every_3 = EMA(a, decay=0.95), EMA(b, decay=0.95, every=3)
    for t in range(12):
        if t % 3 == 0:
            _move(a, t), _move(b, t)
        before = {k: v.clone() for k, v in every_3.shadow.items()}
        every_step.update(a)
        every_3.update(b)
        if (t + 1) % 3:
            assert all(torch.equal(before[k], v) for k, v in every_3.shadow.items()), t
            assert every_3.num_updates == 3 * ((t + 1) // 3)
    assert every_3.num_updates == every_3.num_steps == 12
    for k, v in every_step.shadow.items():
        torch.testing.assert_close(every_3.shadow[k], v, rtol=1e-5, atol=1e-6, msg=k)
    assert every_3.keep_over(0, 3) == pytest.approx((1 / 10) * (2 / 11) * (3 / 12))


def test_resume_between_folds_is_exact():
    """4 steps, a save (shadow + counters), then a fresh EMA goes on: bitwise the
    uninterrupted one (the pending step folds in where it would have)."""
    straight_net, net = _net(), _net()
    straight = EMA(straight_net, decay=0.99, every=3)
    first = EMA(net, decay=0.99, every=3)
    for t in range(4):
        _move(straight_net, t), _move(net, t)
        straight.update(straight_net)
        first.update(net)
    assert (first.num_updates, first.num_steps) == (3, 4)
    saved = {k: v.clone() for k, v in first.state_dict().items()}
    resumed = EMA(net, decay=0.99, every=3)
    resumed.load_state_dict(saved, num_updates=first.num_updates, num_steps=4)
    for t in range(4, 9):
        _move(straight_net, t), _move(net, t)
        straight.update(straight_net)
        resumed.update(net)
    assert resumed.num_updates == straight.num_updates == 9
    for k, v in straight.shadow.items():
        assert torch.equal(resumed.shadow[k], v), k


def test_bad_arguments_are_named():
    net = _net()
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="every"):
            EMA(net, every=bad)
    with pytest.raises(ValueError, match="decay"):
        EMA(net, decay=1.5)
    ema = EMA(net)
    with pytest.raises(ValueError, match="num_updates <= num_steps"):
        ema.load_state_dict(ema.state_dict(), num_updates=5, num_steps=3)
    with pytest.raises(ValueError, match="missing"):
        ema.load_state_dict({}, num_updates=0)
