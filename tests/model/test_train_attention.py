"""The decoder's training attention on the Triton op (``DIFFKFC_TRAIN_ATTENTION=triton``).

GPU tests: the training forward and backward run through
:func:`diffkfc.triton.attention.key_masked_attention` (self- and cross-attention, padded
batches, bf16 autocast), eagerly and under ``torch.compile``; evaluation (no dropout) keeps
SDPA and gives the same output as the default. CPU tests: the setting is checked, and the
CPU never takes the Triton path.
"""
from __future__ import annotations

import pytest
import torch

from diffkfc.model import layers

from .test_gpu import _setup

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def test_setting_is_checked(monkeypatch):
    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "flash")
    with pytest.raises(ValueError, match="DIFFKFC_TRAIN_ATTENTION"):
        layers.train_attention()
    monkeypatch.delenv("DIFFKFC_TRAIN_ATTENTION")
    assert layers.train_attention() == "sdpa"


def test_cpu_training_keeps_sdpa(monkeypatch):
    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
    calls = []
    monkeypatch.setattr(layers, "_triton_attention", lambda *a: calls.append(a))
    q = torch.randn(2, 2, 5, 8)
    out = layers._sdpa(q, q, q, None, 0.1)
    assert out.shape == q.shape and not calls


def _batch(b=6, n=100):
    model, *args = _setup("small", b, n)
    return model, tuple(args)


def _count_calls(monkeypatch):
    calls = []
    real = layers._triton_attention

    def counted(q, k, v, mask, p):
        calls.append((tuple(q.shape), tuple(k.shape)))
        return real(q, k, v, mask, p)

    monkeypatch.setattr(layers, "_triton_attention", counted)
    return calls


@requires_gpu
def test_training_runs_on_the_triton_op(monkeypatch):
    model, args = _batch()
    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
    calls = _count_calls(monkeypatch)
    model.train()
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = model(*args)
    out.float().square().mean().backward()
    layers_n = model.config.decoder_layers
    n = args[0].shape[1]
    assert calls.count(((6, 4, n + 2, 64), (6, 4, n + 2, 64))) == layers_n  # self-attention
    assert calls.count(((6, 4, n + 2, 64), (6, 4, n, 64))) == layers_n  # cross-attention to the memory
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # padding frames never reach real frames, dropout or not
    pad = args[4]
    assert (out[~pad] == 0).all()


@requires_gpu
def test_evaluation_is_unchanged(monkeypatch):
    model, args = _batch()
    model.eval()
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        default = model(*args)
        monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
        calls = _count_calls(monkeypatch)
        triton = model(*args)
    assert not calls and torch.equal(default, triton)


@requires_gpu
def test_pure_pytorch_path_keeps_sdpa(monkeypatch):
    from diffkfc import ops

    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
    calls = _count_calls(monkeypatch)
    q = torch.randn(2, 2, 5, 8, device="cuda")
    with ops.backend("reference"):
        out = layers._sdpa(q, q, q, None, 0.1)
    assert out.shape == q.shape and not calls


@requires_gpu
def test_heads_wider_than_64_keep_sdpa(monkeypatch):
    """The triton op draws dropout for Dh <= 64 only (triton.attention.MAX_DROPOUT_HEAD_DIM)."""
    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
    calls = _count_calls(monkeypatch)
    wide = torch.randn(2, 2, 5, 128, device="cuda")
    assert layers._sdpa(wide, wide, wide, None, 0.1).shape == wide.shape and not calls
    narrow = torch.randn(2, 2, 5, 64, device="cuda")
    layers._sdpa(narrow, narrow, narrow, None, 0.1)
    assert len(calls) == 1


@requires_gpu
@pytest.mark.parametrize("draws", ["4", "8"])
def test_dropout_statistics_match_sdpa(monkeypatch, draws):
    """Over many draws the triton op's dropout has SDPA's mean and spread (another stream,
    the same distribution): the mean output of 200 calls, and the per-call variance; with
    either of the op's random streams (4 or 8 keys a Philox call)."""
    monkeypatch.setenv("DIFFKFC_TRITON_DROPOUT_DRAWS", draws)
    g = torch.Generator(device="cuda").manual_seed(0)
    q, k, v = (torch.randn(4, 2, 50, 64, device="cuda", dtype=torch.bfloat16, generator=g) for _ in range(3))
    valid = torch.arange(50, device="cuda")[None] < torch.tensor([50, 45, 30, 12], device="cuda")[:, None]
    mask = layers.sdpa_key_mask(valid)
    runs = {}
    for kind in ("sdpa", "triton"):
        monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", kind)
        runs[kind] = torch.stack([layers._sdpa(q, k, v, mask, 0.3).float() for _ in range(200)])
    exact = layers._sdpa(q, k, v, mask, 0.0).float()
    for kind, r in runs.items():
        assert (r.mean(0) - exact).abs().mean() < 0.02, kind
    ratio = runs["triton"].var(0).mean() / runs["sdpa"].var(0).mean()
    assert 0.9 < ratio.item() < 1.1, ratio


@requires_gpu
def test_compiled_training_runs_on_the_triton_op(monkeypatch):
    """Inductor's forward and backward graphs launch the triton kernels."""
    from torch._inductor.utils import run_and_get_code

    model, args = _batch()
    monkeypatch.setenv("DIFFKFC_TRAIN_ATTENTION", "triton")
    model.train()
    compiled = torch.compile(model)

    def step():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = compiled(*args)
        out.float().square().mean().backward()
        return out

    _, codes = run_and_get_code(step)
    code = "\n".join(codes)
    assert "_dma_fwd_kernel" in code and "_dma_bwd_dkdv_kernel" in code
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
