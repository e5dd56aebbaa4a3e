"""The fused residual add + LayerNorm kernel and the decoder path that uses it.

On the CPU the kernel runs under ``TRITON_INTERPRET=1`` (set by ``tests/conftest.py``);
the GPU run of ``tests/sampling/test_graph.py`` compares the whole fast path with the
pure-PyTorch one.
"""
from __future__ import annotations

import os

import pytest
import torch

from diffkfc import ops
from diffkfc.model import DiffKFC, model_config
from diffkfc.model import layers as L

pytest.importorskip("triton")
if not torch.cuda.is_available() and os.environ.get("TRITON_INTERPRET") != "1":
    pytest.skip("triton on CPU needs TRITON_INTERPRET=1 (set by tests/conftest.py)", allow_module_level=True)

from diffkfc.triton.norm import add_layer_norm  # noqa: E402

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
# bf16 / fp16: the interpreter rounds float32 -> bfloat16 its own way (one ulp off at most)
TOL = {torch.float32: (1e-5, 1e-5), torch.float16: (2e-3, 2e-3), torch.bfloat16: (1.6e-2, 2e-2)}


def _norm(width, dtype, affine=True):
    norm = torch.nn.LayerNorm(width, elementwise_affine=affine).to(DEVICE)
    if affine:
        with torch.no_grad():
            norm.weight.normal_()
            norm.bias.normal_()
    return norm.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("width", [512, 100, 1])
def test_add_layer_norm_equals_add_then_layer_norm(dtype, width):
    torch.manual_seed(width)
    norm = _norm(width, dtype)
    x = (torch.randn(3, 7, width, device=DEVICE) * 3).to(dtype)
    y = torch.randn(3, 7, width, device=DEVICE).to(dtype)
    rtol, atol = TOL[dtype]
    s, h = add_layer_norm(x, y, norm)
    assert s.dtype == h.dtype == dtype and s.shape == h.shape == x.shape
    torch.testing.assert_close(s, x + y, rtol=rtol, atol=atol)
    torch.testing.assert_close(h, norm(x + y), rtol=rtol, atol=atol)
    same, h2 = add_layer_norm(x, None, norm)  # the LayerNorm alone
    assert same is x
    torch.testing.assert_close(h2, norm(x), rtol=rtol, atol=atol)


def test_add_layer_norm_strides_no_affine_and_errors():
    torch.manual_seed(0)
    norm = _norm(64, torch.float32, affine=False)
    base = torch.randn(4, 10, 128, device=DEVICE)
    x, y = base[..., :64], base[..., 64:]  # rows with a stride of 128
    s, h = add_layer_norm(x, y, norm)
    torch.testing.assert_close(h, norm(x + y), rtol=1e-5, atol=1e-5)
    xt = torch.randn(64, 4, device=DEVICE).t()  # last dim not unit-stride
    torch.testing.assert_close(add_layer_norm(xt, None, norm)[1], norm(xt), rtol=1e-5, atol=1e-5)
    assert add_layer_norm(torch.zeros(0, 64, device=DEVICE), None, norm)[1].shape == (0, 64)
    with pytest.raises(ValueError, match="norm is over"):
        add_layer_norm(torch.zeros(2, 32, device=DEVICE), None, norm)
    with pytest.raises(ValueError, match="y must match x"):
        add_layer_norm(x, y.double(), norm)
    with pytest.raises(ValueError, match="float32, float16 or bfloat16"):
        add_layer_norm(x.double(), None, norm.double())


def test_decoder_fused_path_matches_eager(monkeypatch):
    """DIFFKFC_FUSED_NORM=1: the pre-norm decoder with every add fused into the next
    LayerNorm gives the eager result; off by default on the CPU, with DIFFKFC_FUSED_NORM=0,
    with autograd, in training mode and under the reference backend."""
    torch.manual_seed(0)
    net = DiffKFC(model_config("tiny", feature_dim=263)).to(DEVICE).eval()
    dec = net.decoder
    b, n, d = 2, 17, net.config.d_model
    x, memory = torch.randn(b, n, d, device=DEVICE), torch.randn(b, n - 2, d, device=DEVICE)
    key_mask = torch.ones(b, n, dtype=torch.bool, device=DEVICE)
    key_mask[1, -3:] = False
    calls = []
    fused = L.Decoder._forward_fused
    monkeypatch.setattr(L.Decoder, "_forward_fused", lambda self, *a: calls.append(1) or fused(self, *a))
    with torch.inference_mode():
        monkeypatch.setenv("DIFFKFC_FUSED_NORM", "0")
        eager = dec(x, key_mask, memory, None)
        assert not calls
        monkeypatch.delenv("DIFFKFC_FUSED_NORM")
        dec(x, key_mask, memory, None)
        assert not calls  # 34 rows, below FUSED_NORM_MIN_ROWS (on CUDA; on the CPU: only when asked for)
        monkeypatch.setattr(L, "FUSED_NORM_MIN_ROWS", 1)
        dec(x, key_mask, memory, None)
        assert bool(calls) == (DEVICE == "cuda")  # the default: on for CUDA tensors
        calls.clear()
        monkeypatch.setenv("DIFFKFC_FUSED_NORM", "yes")
        with pytest.raises(ValueError, match="DIFFKFC_FUSED_NORM"):
            dec(x, key_mask, memory, None)
        monkeypatch.setenv("DIFFKFC_FUSED_NORM", "1")
        out = dec(x, key_mask, memory, None)
        assert calls
        torch.testing.assert_close(out, eager, rtol=1e-5, atol=1e-5)
        with ops.backend("reference"):
            dec(x, key_mask, memory, None)
    assert len(calls) == 1  # the reference backend stays pure PyTorch
    dec(x, key_mask, memory, None)  # autograd on
    dec.train()
    with torch.no_grad():
        dec(x, key_mask, memory, None)  # dropout on
    assert len(calls) == 1
