"""Clipping folded into fused Adam's ``grad_scale`` (``DIFFKFC_CLIP_IN_ADAM=1``): the same
update as ``clip_grad_norm_`` followed by the step (bit for bit when nothing is clipped),
the same returned norm, and the plain path wherever Adam is not fused."""
from __future__ import annotations

import pytest
import torch

from diffkfc.training import clipping


def _net_and_grads(scale: float, seed: int = 0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.GELU(), torch.nn.Linear(5, 3))
    x = torch.randn(11, 7)
    (scale * net(x).square().sum()).backward()
    return net


def _step(monkeypatch, setting: str, scale: float, fused: bool = True):
    monkeypatch.setenv("DIFFKFC_CLIP_IN_ADAM", setting)
    net = _net_and_grads(scale)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, fused=fused)
    norm = clipping.clip_gradients([p for p in net.parameters()], 1.0, opt)
    opt.step()
    return norm, [p.detach().clone() for p in net.parameters()], opt


def test_setting_is_checked(monkeypatch):
    monkeypatch.setenv("DIFFKFC_CLIP_IN_ADAM", "on")
    with pytest.raises(ValueError, match="DIFFKFC_CLIP_IN_ADAM"):
        clipping.clip_in_adam()
    monkeypatch.delenv("DIFFKFC_CLIP_IN_ADAM")
    assert not clipping.clip_in_adam()


def test_clipped_step_matches_clip_grad_norm(monkeypatch):
    norm0, w0, opt0 = _step(monkeypatch, "0", 100.0)
    norm1, w1, opt1 = _step(monkeypatch, "1", 100.0)
    assert norm0 > 10  # the gradients were clipped
    assert getattr(opt0, "grad_scale", None) is None and float(opt1.grad_scale) > 10
    torch.testing.assert_close(norm1, norm0, rtol=1e-6, atol=0)
    for a, b in zip(w0, w1):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
    # Adam's first step hardly depends on the gradients' scale; its moments do: they hold the
    # clipped gradients
    for p0, p1 in zip(opt0.param_groups[0]["params"], opt1.param_groups[0]["params"]):
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(opt1.state[p1][key], opt0.state[p0][key], rtol=1e-5, atol=1e-12)


def test_unclipped_step_is_bitwise_the_same(monkeypatch):
    norm0, w0, _ = _step(monkeypatch, "0", 1e-3)
    norm1, w1, opt1 = _step(monkeypatch, "1", 1e-3)
    assert norm0 < 1 and float(opt1.grad_scale) == 1.0
    assert all(torch.equal(a, b) for a, b in zip(w0, w1))


def test_unfused_adam_keeps_clip_grad_norm(monkeypatch):
    norm0, w0, _ = _step(monkeypatch, "0", 100.0, fused=False)
    norm1, w1, opt1 = _step(monkeypatch, "1", 100.0, fused=False)
    assert getattr(opt1, "grad_scale", None) is None
    assert torch.equal(norm0, norm1) and all(torch.equal(a, b) for a, b in zip(w0, w1))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("graphs", [False, True], ids=["eager", "step_graphs"])
def test_training_steps_on_the_gpu_match(monkeypatch, graphs):
    """The training step (fused Adam on CUDA) with the clipping in Adam, eager and recorded as a
    step graph, against the default clipping: the same losses, norms and weights."""
    from diffkfc.training.data import seed_globals, step_generator, step_seed

    from .test_step_graphs import _steps

    runs = []
    for setting in ("0", "1"):
        monkeypatch.setenv("DIFFKFC_CLIP_IN_ADAM", setting)
        step, net, batches = _steps(graphs and setting == "1")
        terms = []
        for i in range(6):
            seed = step_seed(0, i, 0, 1)
            seed_globals(seed)
            b, emb = batches[i % 2]
            out = step(b, emb, step_generator(seed, torch.device("cuda")))
            terms.append(torch.stack([out["loss"], out["grad_norm"]]).cpu())
        moments = [step.optimizer.state[p]["exp_avg"].clone() for p in net.parameters()]
        runs.append((torch.stack(terms), [p.detach().clone() for p in net.parameters()], moments, step))
    (t0, w0, m0, _), (t1, w1, m1, step1) = runs
    assert float(step1.optimizer.grad_scale) >= 1.0
    assert (t0[:, 1] > 1.0).any()  # some step was clipped
    # the first step starts from the same weights: the same loss and norm up to the GPU's summation order
    torch.testing.assert_close(t1[0], t0[0], rtol=1e-5, atol=1e-6)
    # later steps differ by float32 rounding (g / (1 / c) against g · c) and the GPU's run-to-run
    # summation order, amplified over six steps at gradient norms of ~10²: 1e-3 is that drift
    # (the H200 showed 1.6e-4), where a dropped scale would be off by the clipping factor (> 1)
    torch.testing.assert_close(t1, t0, rtol=1e-3, atol=1e-5)
    # Adam moves each weight by up to lr (1e-3) a step whatever the gradient's scale, and by the sign of
    # near-zero moments, so the weights agree to a fifth of one step (the H200 showed 4e-5)
    for a, b in zip(w1, w0):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=2e-4)
    for a, b in zip(m1, m0):  # Adam's first moments carry the clipped gradients' scale
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("setting", ["0", "1"])
def test_no_clipping_returns_the_norm_and_leaves_the_gradients(monkeypatch, setting):
    monkeypatch.setenv("DIFFKFC_CLIP_IN_ADAM", setting)
    net = _net_and_grads(100.0)
    grads = [p.grad.clone() for p in net.parameters()]
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    opt.grad_scale = torch.tensor(3.0)  # left by an earlier clipped step
    norm = clipping.clip_gradients(list(net.parameters()), 0.0, opt)
    expected = torch.linalg.vector_norm(torch.cat([g.reshape(-1) for g in grads]))
    torch.testing.assert_close(norm, expected)
    assert opt.grad_scale is None and all(torch.equal(p.grad, g) for p, g in zip(net.parameters(), grads))
