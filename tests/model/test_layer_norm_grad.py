"""LayerNorms whose weight and bias gradients come from ATen's kernel (``DIFFKFC_LN_GRAD=1``).

The operator gives ``Σ dy·x̂`` and ``Σ dy``; the layer gives ``nn.LayerNorm``'s output and
gradients (to rounding) in training, eagerly, compiled and under autocast, and is
``nn.LayerNorm`` itself elsewhere; the model trains the same function.
"""
from __future__ import annotations

import pytest
import torch
from torch import nn

from diffkfc.model import layer_norm as ln

from ._helpers import (check_compiled_layer, check_compiled_switch_on_gpu, check_model_switch, check_switch,
                       layer_grads, tiny_model)

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def test_setting_is_checked(monkeypatch):
    check_switch(monkeypatch, "DIFFKFC_LN_GRAD", ln.ln_grad_kernel)


def _stats(x):
    _, mean, rstd = torch.native_layer_norm(x, [x.shape[-1]], None, None, 1e-5)
    return mean, rstd


def test_the_operator_gives_the_affine_sums():
    g = torch.Generator().manual_seed(0)
    x, dy = torch.randn(3, 9, 16, generator=g) * 3 + 1, torch.randn(3, 9, 16, generator=g)
    mean, rstd = _stats(x)
    w, b = torch.randn(16, generator=g), torch.randn(16, generator=g)
    dw, db = ln.affine_grad(dy, x, mean, rstd, w, b)
    xd = x.double()
    xhat = (xd - xd.mean(-1, keepdim=True)) / (xd.var(-1, unbiased=False, keepdim=True) + 1e-5).sqrt()
    torch.testing.assert_close(dw.double(), (dy.double() * xhat).sum((0, 1)), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(db.double(), dy.double().sum((0, 1)), rtol=1e-5, atol=1e-5)
    assert dw.dtype == db.dtype == torch.float32
    torch.library.opcheck(ln.affine_grad, (dy, x, mean, rstd, w, b))
    with pytest.raises(ValueError, match="grad .* must match x"):
        ln.affine_grad(dy[:, :4], x, mean, rstd, w, b)


def _pair(d=16):
    torch.manual_seed(0)
    ref = nn.LayerNorm(d)
    with torch.no_grad():  # weights away from 1 / 0, so their gradients matter
        ref.weight.uniform_(0.5, 1.5), ref.bias.uniform_(-0.5, 0.5)
    lay = ln.LayerNorm(d)
    lay.load_state_dict(ref.state_dict())
    assert lay.state_dict().keys() == ref.state_dict().keys()
    return ref, lay


@pytest.mark.parametrize("case", ["fp32", "bf16 autocast", "bf16 input"])
def test_training_layer_matches_nn_layer_norm(monkeypatch, case):
    monkeypatch.setenv("DIFFKFC_LN_GRAD", "1")
    ref, lay = _pair()
    x = torch.randn(5, 7, 16, generator=torch.Generator().manual_seed(1)) * 2 + 0.3
    if case == "bf16 input":
        x = x.to(torch.bfloat16)
    y0, dx0, g0 = layer_grads(ref, x, case != "fp32")
    y1, dx1, g1 = layer_grads(lay, x, case != "fp32")
    assert y1.dtype == y0.dtype and dx1.dtype == dx0.dtype  # autocast casts both alike (CUDA: float32)
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-5)
    tol = dict(rtol=1e-2, atol=1e-2) if case == "bf16 input" else dict(rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(dx1.float(), dx0.float(), **tol)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("case", ["switch off", "evaluation", "no grad"])
def test_nn_layer_norm_itself_elsewhere(monkeypatch, case):
    monkeypatch.setenv("DIFFKFC_LN_GRAD", "0" if case == "switch off" else "1")
    ref, lay = _pair()
    x = torch.randn(4, 16)
    if case == "evaluation":
        ref.eval(), lay.eval()
    with torch.set_grad_enabled(case != "no grad"):
        assert torch.equal(lay(x), ref(x))
    if case == "switch off":
        _, dx0, g0 = layer_grads(ref, x)
        _, dx1, g1 = layer_grads(lay, x)
        assert torch.equal(dx0, dx1) and all(torch.equal(g0[n], g1[n]) for n in g0)


def test_the_model_trains_the_same_function(monkeypatch):
    model = tiny_model(dropout=0.0).train()
    assert sum(isinstance(m, ln.LayerNorm) for m in model.decoder.modules()) == 3 * len(model.decoder.layers) + 1
    check_model_switch(monkeypatch, "DIFFKFC_LN_GRAD", model)


def test_compiled_without_graph_breaks(monkeypatch):
    """Dynamo traces the layer and its backward's operator in one graph (CPU Inductor); the
    compiled gradients are the eager ones."""
    monkeypatch.setenv("DIFFKFC_LN_GRAD", "1")
    _, lay = _pair()
    check_compiled_layer(lay, torch.randn(6, 5, 16, generator=torch.Generator().manual_seed(2)))


@requires_gpu
def test_gpu_compiled_training(monkeypatch):
    """The paper model compiled under bf16 autocast on the GPU: the same output and gradients
    (to bf16 rounding) with the switch as without."""
    check_compiled_switch_on_gpu(monkeypatch, "DIFFKFC_LN_GRAD", grad_err=0.05)


@requires_gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32 input", "bf16 input"])
def test_gpu_autocast_layer_matches_nn_layer_norm(monkeypatch, dtype):
    """Under CUDA autocast the input is taken in float32 as nn.LayerNorm's (a bf16 input too:
    the bf16 residual stream): float32 output, and the same input and parameter gradients."""
    monkeypatch.setenv("DIFFKFC_LN_GRAD", "1")
    ref, lay = (m.cuda() for m in _pair(64))
    x = (torch.randn(4, 9, 64, device="cuda") * 2 + 0.3).to(dtype)
    runs = []
    for layer in (ref, lay):
        layer.zero_grad(set_to_none=True)
        xi = x.clone().requires_grad_(True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            y = layer(xi)
        (y.float() * torch.linspace(-1, 2, 64, device="cuda")).square().sum().backward()
        runs.append((y.detach(), xi.grad, [p.grad for p in layer.parameters()]))
    (y0, dx0, g0), (y1, dx1, g1) = runs
    assert y0.dtype == y1.dtype == torch.float32 and dx1.dtype == dx0.dtype == dtype
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dx1.float(), dx0.float(), rtol=1e-2 if dtype == torch.bfloat16 else 1e-4, atol=1e-3)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
