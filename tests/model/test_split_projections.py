"""The decoder's q / k / v as one GEMM each while training (``DIFFKFC_SPLIT_QKV=1``).

The split projections compute the same function as the packed ``qkv`` / ``kv`` GEMM, with
the same parameters: a training forward and backward give the same output and gradients
(float32 on the CPU, bf16 autocast on the GPU, eager and compiled); evaluation keeps the
packed GEMM.
"""
from __future__ import annotations

import pytest
import torch

from diffkfc.model import layers

from ._helpers import check_switch, inputs, loss_and_grads, tiny_model

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def test_setting_is_checked(monkeypatch):
    check_switch(monkeypatch, "DIFFKFC_SPLIT_QKV", layers.split_projections)


def _count_splits(monkeypatch):
    calls = []
    real = layers._split_linear

    def counted(layer, x, parts):
        calls.append(parts)
        return real(layer, x, parts)

    monkeypatch.setattr(layers, "_split_linear", counted)
    return calls


def _compare(model, args, monkeypatch, *, autocast=None, rtol=1e-5, atol=1e-6):
    monkeypatch.setenv("DIFFKFC_SPLIT_QKV", "0")
    out0, g0 = loss_and_grads(model, args, autocast)
    monkeypatch.setenv("DIFFKFC_SPLIT_QKV", "1")
    calls = _count_splits(monkeypatch)
    out1, g1 = loss_and_grads(model, args, autocast)
    layers_n = model.config.decoder_layers
    assert sorted(calls) == [2] * layers_n + [3] * layers_n  # every decoder layer: cross kv, self qkv
    torch.testing.assert_close(out1, out0, rtol=rtol, atol=atol)
    assert g1.keys() == g0.keys()
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], rtol=rtol, atol=atol, msg=name)
    qkv = model.decoder.layers[0].self_attn.qkv.weight.grad
    assert qkv is not None and qkv.abs().sum() > 0  # the packed weight gets its gradient


def test_training_matches_the_packed_gemm(monkeypatch):
    model = tiny_model(dropout=0.0).train()
    x_t, t, text, kf, pad = inputs(model, b=3, n=20, lengths=[20, 13, 7])
    _compare(model, (x_t, t, text, kf, pad), monkeypatch)


def test_bf16_autocast_cpu(monkeypatch):
    model = tiny_model(dropout=0.0).train()
    args = inputs(model, b=2, n=16)
    _compare(model, args, monkeypatch, autocast="cpu", rtol=3e-2, atol=3e-3)


def test_evaluation_keeps_the_packed_gemm(monkeypatch):
    model = tiny_model()
    monkeypatch.setenv("DIFFKFC_SPLIT_QKV", "1")
    calls = _count_splits(monkeypatch)
    with torch.no_grad():
        model(*inputs(model))
    assert not calls


@requires_gpu
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_gpu_bf16_training_matches(monkeypatch, compiled):
    from .test_gpu import _setup

    model, *args = _setup("paper", 6, 120, dropout=0.0)  # dropout off: the same function both ways
    model.train()
    results = []
    for setting in ("0", "1"):
        monkeypatch.setenv("DIFFKFC_SPLIT_QKV", setting)
        calls = _count_splits(monkeypatch)
        torch._dynamo.reset()
        results.append(loss_and_grads(torch.compile(model, dynamic=False) if compiled else model, args, "cuda"))
        assert bool(calls) == (setting == "1")  # the split path ran only when asked (traced, when compiled)
    (out0, g0), (out1, g1) = results
    torch.testing.assert_close(out1, out0, rtol=2e-2, atol=2e-2)
    assert g1.keys() == g0.keys()
    for name in g0:
        err = (g1[name] - g0[name]).abs().max() / g0[name].abs().max().clamp_min(1e-12)
        assert err < 5e-2, name
