"""The pre-norm decoder's residual stream in bf16 while training (``DIFFKFC_BF16_RESIDUAL=1``).

Under bf16 autocast the decoder layers then see bf16 tokens (float32 by default), the
output and every gradient stay close to the float32 stream's, and nothing changes without
autocast, in evaluation or for a post-norm decoder.
"""
from __future__ import annotations

import pytest
import torch

from diffkfc.model import layers

from ._helpers import check_compiled_switch_on_gpu, check_switch, inputs, loss_and_grads, tiny_model

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def test_setting_is_checked(monkeypatch):
    check_switch(monkeypatch, "DIFFKFC_BF16_RESIDUAL", layers.bf16_residual)


def _layer_input_dtypes(model):
    seen = []
    hooks = [layer.register_forward_pre_hook(lambda m, a: seen.append(a[0].dtype)) for layer in model.decoder.layers]
    return seen, hooks


def _both(model, args, monkeypatch, device_type):
    runs = []
    for setting in ("0", "1"):
        monkeypatch.setenv("DIFFKFC_BF16_RESIDUAL", setting)
        seen, hooks = _layer_input_dtypes(model)
        runs.append((*loss_and_grads(model, args, device_type), seen))
        for h in hooks:
            h.remove()
    return runs


def test_autocast_training_keeps_the_stream_in_bf16(monkeypatch):
    model = tiny_model(dropout=0.0, decoder_layers=3).train()
    args = inputs(model, b=3, n=20, lengths=[20, 13, 7])
    (out0, g0, seen0), (out1, g1, seen1) = _both(model, args, monkeypatch, "cpu")
    assert seen0 == [torch.float32] * 3 and seen1 == [torch.bfloat16] * 3
    assert out1.dtype == torch.float32 and torch.isfinite(out1).all()
    torch.testing.assert_close(out1, out0, rtol=5e-2, atol=5e-2)
    assert g1.keys() == g0.keys()
    for name in g0:
        err = (g1[name] - g0[name]).abs().max() / g0[name].abs().max().clamp_min(1e-12)
        assert err < 0.1, name
        assert g1[name].dtype == torch.float32  # the weights' gradients stay float32
    pad = args[4]
    assert (out1[~pad] == 0).all()  # padding frames stay 0


@pytest.mark.parametrize("case", ["float32 training", "evaluation", "post-norm"])
def test_nothing_changes_elsewhere(monkeypatch, case):
    model = tiny_model(dropout=0.0, norm_first=case != "post-norm").train(case != "evaluation")
    args = inputs(model, b=2, n=16)
    device_type = None if case == "float32 training" else "cpu"
    if case == "evaluation":
        runs = []
        for setting in ("0", "1"):
            monkeypatch.setenv("DIFFKFC_BF16_RESIDUAL", setting)
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                runs.append(model(*args))
        assert torch.equal(runs[0], runs[1])
        return
    (out0, g0, seen0), (out1, g1, seen1) = _both(model, args, monkeypatch, device_type)
    assert seen0 == seen1 and torch.bfloat16 not in seen1
    assert torch.equal(out0, out1)
    assert all(torch.equal(g0[n], g1[n]) for n in g0)


@requires_gpu
def test_gpu_compiled_training(monkeypatch):
    check_compiled_switch_on_gpu(monkeypatch, "DIFFKFC_BF16_RESIDUAL", grad_err=0.1)
