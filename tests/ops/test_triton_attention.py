"""The decoder's training attention on the Triton kernels (diffkfc/triton/attention.py):
key mask, ``NK != N`` keys, and attention dropout drawn in the kernels.

Without dropout the op must equal masked SDPA (float64 reference). With dropout its keep
mask is read back from the forward itself (``v`` = the identity, so ``out`` holds ``P · Z /
keep``) and the outputs and gradients of a second call with the same seed must equal the
float64 reference with that mask, i.e. the backward kernels redraw exactly the forward's
numbers. On the CPU the kernels run under ``TRITON_INTERPRET=1`` (16 × 16 tiles).
"""
from __future__ import annotations

import os

import pytest
import torch

pytest.importorskip("triton", reason="triton is not installed (pip install 'diffkfc[triton]')")
from diffkfc.triton import attention, dma  # noqa: E402

HAS_CUDA = torch.cuda.is_available()
DEVICE = "cuda" if HAS_CUDA else "cpu"
if not HAS_CUDA and os.environ.get("TRITON_INTERPRET") != "1":
    pytest.skip("triton on CPU needs TRITON_INTERPRET=1 (set by tests/conftest.py)", allow_module_level=True)


def _inputs(b, h, n, nk, dh, seed, dtype=torch.float32, p_valid=0.7):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, n, dh, generator=g)
    k, v = torch.randn(b, h, nk, dh, generator=g), torch.randn(b, h, nk, dh, generator=g)
    valid = torch.rand(b, nk, generator=g) < p_valid
    valid[:, 0] = True
    return [t.to(DEVICE, dtype) for t in (q, k, v)] + [valid.to(DEVICE)]


def _reference(q, k, v, valid, scale, grad, keep=None, dropout_p=0.0):
    """float64: masked softmax, then ``P · keep / (1 - p)`` when a keep mask is given."""
    q, k, v = (t.detach().double().requires_grad_(True) for t in (q, k, v))
    s = (q @ k.transpose(-1, -2)) * scale
    s = s.masked_fill(~valid[:, None, None, :], float("-inf"))
    p = torch.softmax(s, -1)
    if keep is not None:
        p = p * keep.double() / (1.0 - dropout_p)
    out = p @ v
    return (out, *torch.autograd.grad(out, (q, k, v), grad.double()))


def _op(q, k, v, valid, grad, **kw):
    q, k, v = (t.detach().requires_grad_(True) for t in (q, k, v))
    out = attention.key_masked_attention(q, k, v, valid, **kw)
    return (out, *torch.autograd.grad(out, (q, k, v), grad))


@pytest.mark.parametrize("n,nk", [(37, 37), (39, 37), (20, 45), (1, 5)])
def test_without_dropout_matches_masked_softmax(n, nk):
    q, k, v, valid = _inputs(2, 2, n, nk, 16, seed=n + nk)
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(1)).to(DEVICE)
    got = _op(q, k, v, valid, grad)
    want = _reference(q, k, v, valid, 16 ** -0.5, grad)
    for name, a, w in zip(("out", "dq", "dk", "dv"), got, want):
        assert a.shape == w.shape, name
        assert (a.double() - w).abs().max().item() < 2e-5, name


def _keep_mask(b, h, n, nk, valid, seed, dropout_p, dh=32):
    """The keep mask the kernels draw for ``seed``: forwards with ``q = k = 0`` (uniform
    probabilities over the valid keys) and ``v`` = ``dh`` columns of the identity, so the
    output's column ``d`` is nonzero where key ``c·dh + d`` is kept (``dh`` = the head size
    of the model's tiles: a head size of ``NK`` would test other tiles than the op's)."""
    z = torch.zeros(b, h, n, dh, device=DEVICE)
    zk = torch.zeros(b, h, nk, dh, device=DEVICE)
    eye = torch.eye(nk, (nk + dh - 1) // dh * dh, device=DEVICE)
    cols = [attention.key_masked_attention(z, zk, eye[:, c:c + dh].expand(b, h, nk, dh).contiguous(), valid,
                                           dropout_p=dropout_p, seed=seed) for c in range(0, eye.shape[1], dh)]
    return torch.cat(cols, dim=-1)[..., :nk] != 0


@pytest.fixture(params=[4, 8], ids=["draws4", "draws8"])
def draws(request, monkeypatch):
    """Both random streams of the kernels: 4 float32 uniforms or 8 16-bit numbers a Philox call."""
    monkeypatch.setenv("DIFFKFC_TRITON_DROPOUT_DRAWS", str(request.param))
    return request.param


# on the GPU also several tiles of every kernel (64- / 128-row tiles) and a partial last group
@pytest.mark.parametrize("n,nk,dh", [(30, 30, 32), (32, 30, 32), (17, 25, 32)]
                         + ([(150, 148, 32), (200, 197, 32), (150, 148, 64)] if HAS_CUDA else []))
def test_dropout_backward_redraws_the_forward_mask(n, nk, dh, draws):
    b, h, p = 2, 2, 0.3
    seed = torch.tensor([12345], dtype=torch.int64, device=DEVICE)
    q, k, v, valid = _inputs(b, h, n, nk, dh, seed=n * nk)
    keep = _keep_mask(b, h, n, nk, valid, seed, p)
    # dropped: about p of the valid scores; invalid keys never carry probability
    frac = 1.0 - keep[valid[:, None, None, :].expand(b, h, n, nk)].float().mean().item()
    assert 0.2 < frac < 0.4, frac
    assert not keep[~valid[:, None, None, :].expand(b, h, n, nk)].any()
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(2)).to(DEVICE)
    got = _op(q, k, v, valid, grad, dropout_p=p, seed=seed)
    want = _reference(q, k, v, valid, dh ** -0.5, grad, keep=keep, dropout_p=dma.effective_dropout(p, draws))
    for name, a, w in zip(("out", "dq", "dk", "dv"), got, want):
        assert (a.double() - w).abs().max().item() < 5e-5, name


@pytest.mark.parametrize("dh", [148, 256])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_head_sizes_above_128_match_masked_softmax(dh, dtype):
    """``Dh`` in (128, 256] (padded to 256 columns: other tiles than the model's Dh 64)."""
    q, k, v, valid = _inputs(2, 1, 40, 37, dh, seed=dh, dtype=dtype)
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(3)).to(DEVICE, dtype)
    got = _op(q, k, v, valid, grad)
    want = _reference(q, k, v, valid, dh ** -0.5, grad)
    tol = 2e-5 if dtype == torch.float32 else 3e-2
    for name, a, w in zip(("out", "dq", "dk", "dv"), got, want):
        err = (a.double() - w).abs().max().item()
        assert err < tol * max(1.0, w.abs().max().item()), (name, err)


def test_dropout_seeds_and_heads_draw_different_masks(draws):
    b, h, n, p = 1, 2, 24, 0.5
    valid = torch.ones(b, n, dtype=torch.bool, device=DEVICE)
    one = _keep_mask(b, h, n, n, valid, torch.tensor([7], device=DEVICE), p)
    again = _keep_mask(b, h, n, n, valid, torch.tensor([7], device=DEVICE), p)
    other = _keep_mask(b, h, n, n, valid, torch.tensor([8], device=DEVICE), p)
    assert torch.equal(one, again)
    assert not torch.equal(one, other)
    assert not torch.equal(one[0, 0], one[0, 1])  # each head its own stream


def test_dropout_takes_key_tiles_of_32_or_more():
    """The forward and dq kernels draw dropout on key tiles of >= 32 keys (16-key tiles drew
    wrong masks on an H200); the dk / dv kernel's key tiles own its accumulators, unchanged."""
    q = torch.zeros(2, 2, 40, 16)
    for kind in ("fwd", "dq"):
        assert dma._blocks(kind, q, 16, 39).block_n == 16  # the interpreter's 16 x 16 tiles
        assert dma._blocks(kind, q, 16, 39, dropout=True).block_n == dma.DROPOUT_MIN_KEY_TILE == 32
    assert dma._blocks("dkdv", q, 16, 39, dropout=True) == dma._blocks("dkdv", q, 16, 39)


def test_opaque_pair_gives_the_same_numbers(monkeypatch):
    """``DIFFKFC_TRITON_ATTENTION_OPAQUE=1`` (the ops as opaque custom_ops on the GPU) runs the
    same kernels: the same outputs and gradients for the same seed, eager and compiled."""
    q, k, v, valid = _inputs(2, 2, 40, 38, 32, seed=9)
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(5)).to(DEVICE)
    seed = torch.tensor([77], dtype=torch.int64, device=DEVICE)
    runs = {}
    for setting in ("0", "1"):
        monkeypatch.setenv("DIFFKFC_TRITON_ATTENTION_OPAQUE", setting)
        assert attention.opaque() == (setting == "1")
        runs[setting] = _op(q, k, v, valid, grad, dropout_p=0.2, seed=seed)
        if HAS_CUDA:  # compiled: triton_op traced by Inductor against the opaque custom_op
            torch._dynamo.reset()
            fn = torch.compile(lambda *t: attention.key_masked_attention(*t, dropout_p=0.2, seed=seed), fullgraph=True)
            qc = q.detach().requires_grad_(True)
            out = fn(qc, k, v, valid)
            torch.testing.assert_close(out, runs[setting][0], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(torch.autograd.grad(out, qc, grad)[0], runs[setting][1], rtol=1e-5, atol=1e-6)
    for a, b in zip(runs["0"], runs["1"]):
        assert torch.equal(a, b)
    monkeypatch.setenv("DIFFKFC_TRITON_ATTENTION_OPAQUE", "yes")
    with pytest.raises(ValueError, match="DIFFKFC_TRITON_ATTENTION_OPAQUE"):
        attention.opaque()


def test_effective_dropout_of_16_bit_numbers():
    assert dma.effective_dropout(0.1, 4) == 0.1
    assert dma.effective_dropout(0.1, 8) == 6554 / 65536
    assert abs(dma.effective_dropout(0.3, 8) - 0.3) <= 2 ** -17
    assert dma.effective_dropout(0.9999999, 8) == 65535 / 65536  # never every score


def test_dropout_draws_setting_is_checked(monkeypatch):
    monkeypatch.setenv("DIFFKFC_TRITON_DROPOUT_DRAWS", "16")
    with pytest.raises(ValueError, match="DIFFKFC_TRITON_DROPOUT_DRAWS"):
        dma.dropout_draws()


def test_bad_arguments_name_the_argument():
    q, k, v, valid = _inputs(1, 1, 8, 8, 16, seed=0)
    with pytest.raises(ValueError, match="dropout_p"):
        attention.key_masked_attention(q, k, v, valid, dropout_p=1.0)
    with pytest.raises(ValueError, match="key_valid"):
        attention.key_masked_attention(q, k, v, valid[:, :4])
    with pytest.raises(ValueError, match="k and v"):
        attention.key_masked_attention(q, k[..., :8], v, valid)
    with pytest.raises(ValueError, match="dropout_p > 0 needs a head size Dh <= 64"):
        wide = torch.zeros(1, 1, 8, 65, device=DEVICE)
        attention.key_masked_attention(wide, wide, wide, valid, dropout_p=0.1)
    with pytest.raises(ValueError, match="seed"):
        attention.key_masked_attention(q, k, v, valid, dropout_p=0.1, seed=torch.zeros(2, dtype=torch.int64))
