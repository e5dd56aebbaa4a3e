"""Linear layers whose bias gradient is one ATen column sum (``DIFFKFC_BIAS_GRAD=1``), or whose
bias is added after a plain product (``DIFFKFC_SPLIT_BIAS=1``).

The operator sums over every leading dimension in float32 and returns the bias's dtype; the
layer gives ``nn.Linear``'s output and gradients (to rounding) in training, ``nn.Linear``
itself elsewhere, eagerly and compiled; the model's parameters and function are the same.
"""
from __future__ import annotations

import pytest
import torch
from torch import nn

from diffkfc.model import bias

from ._helpers import (check_compiled_layer, check_compiled_switch_on_gpu, check_model_switch, check_switch,
                       layer_grads, layer_weights, tiny_model)

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


SWITCHES = ["DIFFKFC_BIAS_GRAD", "DIFFKFC_SPLIT_BIAS"]


def test_setting_is_checked(monkeypatch):
    check_switch(monkeypatch, "DIFFKFC_BIAS_GRAD", bias.bias_grad_sum)
    check_switch(monkeypatch, "DIFFKFC_SPLIT_BIAS", bias.split_bias)


@pytest.mark.parametrize("dtype,out", [(torch.float32, torch.float32), (torch.bfloat16, torch.float32),
                                       (torch.bfloat16, torch.bfloat16), (torch.float64, torch.float64)])
def test_the_operator_sums_over_leading_dimensions(dtype, out):
    g = torch.randn(3, 17, 24, generator=torch.Generator().manual_seed(0)).to(dtype)
    got = bias.bias_grad(g, out)
    assert got.shape == (24,) and got.dtype == out
    want = g.double().sum((0, 1))
    tol = 1e-5 if out == torch.float32 and dtype != torch.bfloat16 else 1e-2
    torch.testing.assert_close(got.double(), want, rtol=tol, atol=tol * 10)
    assert torch.equal(bias.bias_grad(g[0, 0], out), g[0, 0].to(out))  # one row: itself


def test_the_operator_checks_and_registers():
    with pytest.raises(ValueError, match="grad must have at least one dimension"):
        bias.bias_grad(torch.tensor(1.0), torch.float32)
    torch.library.opcheck(bias.bias_grad, (torch.randn(4, 6, 8), torch.float32))


def _pair(bias_on: bool = True):
    torch.manual_seed(0)
    ref = nn.Linear(16, 24, bias=bias_on)
    lin = bias.Linear(16, 24, bias=bias_on)
    lin.load_state_dict(ref.state_dict())
    assert lin.state_dict().keys() == ref.state_dict().keys()
    return ref, lin


@pytest.mark.parametrize("env", SWITCHES)
@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16"])
def test_training_layer_matches_nn_linear(monkeypatch, autocast, env):
    monkeypatch.setenv(env, "1")
    ref, lin = _pair()
    x = torch.randn(5, 7, 16, generator=torch.Generator().manual_seed(1))
    y0, dx0, g0 = layer_grads(ref, x, autocast, top=1.0)
    y1, dx1, g1 = layer_grads(lin, x, autocast, top=1.0)
    assert y1.dtype == y0.dtype and g1["bias"].dtype == torch.float32
    tol = dict(rtol=2e-2, atol=2e-2) if autocast else dict(rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(y1, y0, **tol)
    torch.testing.assert_close(dx1, dx0, **tol)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], **tol)
    # the bias gradient is the column sum of the output's gradient, whatever the path
    y = lin(x.requires_grad_(False))
    w = layer_weights(24, 1.0)
    assert torch.allclose(g1["bias"], (2 * (y0.float() * w) * w).sum((0, 1)).float(), rtol=2e-2 if autocast else 1e-5,
                          atol=2e-2 if autocast else 1e-4)
    assert y.shape == y0.shape


@pytest.mark.parametrize("env", SWITCHES)
@pytest.mark.parametrize("case", ["switch off", "evaluation", "no grad", "no bias"])
def test_nn_linear_itself_elsewhere(monkeypatch, case, env):
    monkeypatch.setenv(env, "0" if case == "switch off" else "1")
    ref, lin = _pair(bias_on=case != "no bias")
    x = torch.randn(4, 16)
    if case == "evaluation":
        ref.eval(), lin.eval()
    with torch.set_grad_enabled(case != "no grad"):
        assert torch.equal(lin(x), ref(x))
    if case in ("switch off", "no bias"):  # and the same gradients, bit for bit
        _, dx0, g0 = layer_grads(ref, x)
        _, dx1, g1 = layer_grads(lin, x)
        assert torch.equal(dx0, dx1) and all(torch.equal(g0[n], g1[n]) for n in g0)


@pytest.mark.parametrize("env", SWITCHES)
def test_the_model_trains_the_same_function(monkeypatch, env):
    model = tiny_model(dropout=0.0).train()
    assert any(isinstance(m, bias.Linear) for m in model.decoder.modules())
    check_model_switch(monkeypatch, env, model)


@pytest.mark.parametrize("env", SWITCHES)
def test_compiled_without_graph_breaks(monkeypatch, env):
    """Dynamo traces the layer's bias add (and its backward's operator) in one graph (CPU Inductor),
    and the compiled gradients are the eager ones."""
    monkeypatch.setenv(env, "1")
    _, lin = _pair()
    check_compiled_layer(lin, torch.randn(6, 16, generator=torch.Generator().manual_seed(2)))


def test_split_bias_compiles_to_a_plain_product(monkeypatch):
    """With DIFFKFC_SPLIT_BIAS=1 Inductor's forward calls ``mm`` and adds the bias in its own
    kernel (fused with the GELU after it); without, it calls ``addmm``."""
    from torch._inductor.utils import run_and_get_code

    _, lin = _pair()
    x = torch.randn(6, 16)
    codes = {}
    for setting in ("0", "1"):
        monkeypatch.setenv("DIFFKFC_SPLIT_BIAS", setting)
        torch._dynamo.reset()
        fn = torch.compile(lambda t: torch.nn.functional.gelu(lin(t)), fullgraph=True)
        lin.train()  # the training forward, the weights needing gradients: the switch's path
        out, code = run_and_get_code(fn, x)
        codes[setting] = "\n".join(code)
        torch.testing.assert_close(out, torch.nn.functional.gelu(torch.nn.functional.linear(x, lin.weight, lin.bias)),
                                   rtol=1e-5, atol=1e-6)
    assert "addmm" in codes["0"]
    assert "addmm" not in codes["1"] and "extern_kernels.mm(" in codes["1"]


@requires_gpu
@pytest.mark.parametrize("env", SWITCHES)
def test_gpu_compiled_training(monkeypatch, env):
    """The paper model compiled under bf16 autocast on the GPU: the same output and gradients
    (to bf16 rounding) with the switch as without."""
    check_compiled_switch_on_gpu(monkeypatch, env, grad_err=0.05)
