"""Tiny synthetic inputs for the model tests (built here, independent of diffkfc.data)."""
from __future__ import annotations

import torch

from diffkfc.model import DiffKFC, Keyframes, model_config

D = 12


def tiny_model(seed: int = 0, **overrides) -> DiffKFC:
    torch.manual_seed(seed)
    overrides.setdefault("feature_dim", D)
    return DiffKFC(model_config("tiny", **overrides)).eval()


def inputs(model: DiffKFC, b: int = 3, n: int = 20, lengths=None, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    d, e = model.config.feature_dim, model.config.text_dim
    lengths = torch.tensor(lengths if lengths is not None else [n] * b)
    pad = torch.arange(n)[None] < lengths[:, None]
    x_t = torch.randn(b, n, d, generator=g)
    text = torch.randn(b, e, generator=g)
    values = torch.randn(b, n, d, generator=g)
    key_idx = torch.stack([torch.tensor([0, int(length) // 2, int(length) - 1]) for length in lengths])
    kf = Keyframes.from_indices(key_idx, values)
    t = torch.randint(0, 1000, (b,), generator=g)
    return x_t, t, text, kf, pad


def check_switch(monkeypatch, env: str, read) -> None:
    """A ``0`` / ``1`` environment switch: off when unset, on at ``1``, a clear error otherwise."""
    import pytest

    monkeypatch.setenv(env, "yes")
    with pytest.raises(ValueError, match=env):
        read()
    monkeypatch.setenv(env, "1")
    assert read()
    monkeypatch.delenv(env)
    assert not read()


def loss_and_grads(model, args, autocast: str | None = None):
    """A training forward (under bf16 autocast on ``autocast``'s device type, if given) and the
    backward of the mean squared output: ``(output as float32, {parameter name: gradient})``."""
    model.zero_grad(set_to_none=True)
    if autocast is None:
        out = model(*args)
    else:
        with torch.autocast(autocast, dtype=torch.bfloat16):
            out = model(*args)
    out.float().square().mean().backward()
    return out.detach().float(), {n: p.grad.detach().clone() for n, p in model.named_parameters()
                                  if p.grad is not None}


def layer_weights(c: int, top: float = 2.0) -> torch.Tensor:
    """The output weights of :func:`layer_grads`' loss: ``linspace(-1, top)`` (unequal)."""
    return torch.linspace(-1, top, c)


def layer_grads(layer, x, autocast: bool = False, owner=None, top: float = 2.0):
    """One layer's output, input gradient and ``{parameter name: gradient}`` for the loss
    ``Σ (y · w)²`` (``w``: :func:`layer_weights`), under CPU bf16 autocast if ``autocast``;
    ``owner``: the module whose parameters to report (a compiled layer's original)."""
    owner = layer if owner is None else owner
    owner.zero_grad(set_to_none=True)
    x = x.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        y = layer(x)
    (y.float() * layer_weights(y.shape[-1], top)).square().sum().backward()
    return y.detach(), x.grad, {n: p.grad for n, p in owner.named_parameters()}


def check_compiled_switch_on_gpu(monkeypatch, env: str, grad_err: float = 0.05) -> None:
    """The ``paper`` model compiled under bf16 autocast on the GPU with the switch ``env`` off,
    then on (dropout off: the same function both ways): the outputs close and each gradient
    within ``grad_err`` of its largest element."""
    from .test_gpu import _setup

    model, *args = _setup("paper", 6, 120, dropout=0.0)
    model.train()
    results = []
    for setting in ("0", "1"):
        monkeypatch.setenv(env, setting)
        torch._dynamo.reset()
        results.append(loss_and_grads(torch.compile(model, dynamic=False), args, "cuda"))
    (out0, g0), (out1, g1) = results
    torch.testing.assert_close(out1, out0, rtol=5e-2, atol=5e-2)
    for name in g0:
        err = (g1[name] - g0[name]).abs().max() / g0[name].abs().max().clamp_min(1e-12)
        assert err < grad_err, name


def check_compiled_layer(layer, x) -> None:
    """``layer`` compiled with ``fullgraph=True`` (no graph break; CPU Inductor) gives the
    eager input and parameter gradients of :func:`layer_grads`."""
    torch._dynamo.reset()
    _, dx0, g0 = layer_grads(layer, x)
    _, dx1, g1 = layer_grads(torch.compile(layer, fullgraph=True), x, owner=layer)
    torch.testing.assert_close(dx1, dx0, rtol=1e-5, atol=1e-6)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=1e-5, atol=1e-6)
