"""dct_smoothness (SPEC §2.3): every compiled backend against ``reference``, and the reference
against a loop-by-loop transcription of the spec."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffkfc.ops as ops
from diffkfc import reference

pytestmark = pytest.mark.op("dct_smoothness")


def run(backend, x, key_idx, key_val, half_window, n_basis, lengths=None):
    with ops.backend(backend):
        return ops.dct_smoothness(x, key_idx, key_val, half_window, n_basis, lengths)


def spec_loops(x, key_idx, key_val, hw, n_basis, lengths):
    """SPEC §2.3 transcribed with Python loops (float64), for a few small cases."""
    b, n, d = x.shape
    x = x.double()
    loss = torch.zeros(b, dtype=torch.float64)
    grad = torch.zeros(b, n, d, dtype=torch.float64)
    for bi in range(b):
        length = int(lengths[bi])
        keys = [int(i) for i in key_idx[bi] if i >= 0]
        for k, i in enumerate(key_idx[bi].tolist()):
            if i < 0:
                continue
            win = min(2 * hw + 1, length)
            start = min(max(i - hw, 0), length - win)
            rows = list(range(start, start + win))
            g = torch.stack([key_val[bi, k].double() if f == i else x[bi, f] for f in rows])
            m = min(n_basis, win)
            basis = torch.tensor(
                [[math.sqrt((1 if c == 0 else 2) / win) * math.cos(math.pi * (t + 0.5) * c / win) for c in range(m)]
                 for t in range(win)],
                dtype=torch.float64,
            )
            resid = basis @ (basis.T @ g) - g
            loss[bi] += resid.pow(2).sum() / (win * len(keys))
            for t, f in enumerate(rows):
                if f != i:
                    grad[bi, f] += -2 * resid[t] / (win * len(keys))
        for i in keys:
            grad[bi, i] = 0
        grad[bi, length:] = 0
    return loss, grad


@st.composite
def cases(draw, small=False):
    b = draw(st.integers(1, 3))
    n = draw(st.integers(1, 12 if small else 30))
    d = draw(st.integers(1, 5))
    k = draw(st.integers(0, 4))
    hw = draw(st.integers(0, 7))
    n_basis = draw(st.integers(1, 9))
    use_lengths = draw(st.booleans())
    lengths = [draw(st.integers(1, n)) if use_lengths else n for _ in range(b)]
    key_idx = [
        [draw(st.one_of(st.just(-1), st.just(0), st.just(length - 1), st.integers(-1, length - 1))) for _ in range(k)]
        for length in lengths
    ]
    transposed = draw(st.booleans())
    seed = draw(st.integers(0, 2**31 - 1))
    return (b, n, d), torch.tensor(key_idx, dtype=torch.long).reshape(b, k), torch.tensor(lengths), hw, n_basis, transposed, use_lengths, seed


def build(case, device, dtype):
    (b, n, d), key_idx, lengths, hw, n_basis, transposed, use_lengths, seed = case
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, d, generator=gen, dtype=torch.float64)
    if transposed:
        x = x.transpose(1, 2).contiguous().transpose(1, 2)  # non-contiguous, same values
    key_val = torch.randn(b, key_idx.shape[1], d, generator=gen, dtype=torch.float64)
    return (
        x.to(device=device, dtype=dtype), key_idx.to(device), key_val.to(device=device, dtype=dtype),
        hw, n_basis, lengths.to(device) if use_lengths else None,
    )


def check(backend, args, atol, rtol):
    x, key_idx, key_val, hw, n_basis, lengths = args
    loss, grad = run(backend, *args)
    b, n, _ = x.shape
    assert loss.shape == (b,) and grad.shape == x.shape and grad.dtype == x.dtype
    assert loss.dtype == (torch.float64 if x.dtype == torch.float64 else torch.float32)
    ref_loss, ref_grad = reference.dct_smoothness(x.double(), key_idx, key_val.double(), hw, n_basis, lengths)
    torch.testing.assert_close(loss.double(), ref_loss, atol=atol, rtol=rtol)
    torch.testing.assert_close(grad.double(), ref_grad, atol=atol, rtol=rtol)
    # exact zeros on keyframe rows, padding and keyframe-less sequences
    length = lengths if lengths is not None else torch.full((b,), n, device=x.device)
    for bi in range(b):
        keys = key_idx[bi][key_idx[bi] >= 0]
        assert bool((grad[bi, keys] == 0).all()) and bool((grad[bi, int(length[bi]):] == 0).all())
        if keys.numel() == 0:
            assert float(loss[bi]) == 0.0 and bool((grad[bi] == 0).all())
    return loss, grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["fp32", "fp64"])
def test_matches_reference_random(backend, device, examples, small, dtype):
    if dtype == torch.float64 and backend not in ("cpp", "cuda"):
        pytest.skip(f"{backend} takes no float64")
    tol = dict(atol=1e-5, rtol=1e-4) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-9)

    @settings(max_examples=examples, deadline=None)
    @given(case=cases(small))
    def prop(case):
        check(backend, build(case, device, dtype), **tol)

    prop()


def test_reference_matches_spec_loops():
    """The ground truth itself, against the spec written out with loops."""

    @settings(max_examples=25, deadline=None)
    @given(case=cases(small=True))
    def prop(case):
        x, key_idx, key_val, hw, n_basis, lengths = build(case, "cpu", torch.float64)
        full = lengths if lengths is not None else torch.full((x.shape[0],), x.shape[1])
        loss, grad = spec_loops(x, key_idx, key_val, hw, n_basis, full)
        ref_loss, ref_grad = reference.dct_smoothness(x, key_idx, key_val, hw, n_basis, lengths)
        torch.testing.assert_close(ref_loss, loss)
        torch.testing.assert_close(ref_grad, grad)

    prop()


def edge_case(device, dtype=torch.float64):
    """Keyframes at both edges, short sequences (L = length), -1 entries, overlapping windows."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(4, 16, 3, generator=gen, dtype=torch.float64)
    key_idx = torch.tensor([[0, 15, -1, 5], [6, 7, 8, -1], [2, -1, -1, -1], [-1, -1, -1, -1]])
    key_val = torch.randn(4, 4, 3, generator=gen, dtype=torch.float64)
    lengths = torch.tensor([16, 12, 6, 9])  # row 2: L = 6 < 2 hw + 1
    return x.to(device, dtype), key_idx.to(device), key_val.to(device, dtype), 3, 4, lengths.to(device)


def test_edges_and_overlaps(backend, device):
    args = edge_case(device)
    loss, grad = check(backend, args, atol=1e-10, rtol=1e-9)
    assert float(loss[:3].min()) > 0.01  # a kernel returning zeros cannot pass
    assert float(loss[3]) == 0.0
    spec_loss, spec_grad = spec_loops(*[a.cpu() if isinstance(a, torch.Tensor) else a for a in args])
    torch.testing.assert_close(loss.cpu(), spec_loss)
    torch.testing.assert_close(grad.cpu(), spec_grad)


@pytest.mark.parametrize("keys, half_window, n_basis", [(10, 5, 4), (40, 7, 4), (6, 20, 12)],
                         ids=["paper", "many-keys", "wide-window"])
def test_wide_features_and_many_keyframes(backend, device, keys, half_window, n_basis):
    """More than one 32-feature tile (D = 70), keyframes sharing frames and windows, and
    shapes on both sides of the CUDA kernel's shared-memory limit (the tiled kernel for
    K = 10, L = 11; the column kernel for K = 40, L = 15; 12 bases take two chunks of 8)."""
    gen = torch.Generator().manual_seed(7)
    b, n, d = 3, 64, 70
    lengths = torch.tensor([64, 50, 33])
    key_idx = torch.stack([torch.randint(0, int(length), (keys,), generator=gen) for length in lengths])
    key_idx[2, ::3] = -1
    x = torch.randn(b, n, d, generator=gen, dtype=torch.float64)
    key_val = torch.randn(b, keys, d, generator=gen, dtype=torch.float64)
    for dtype, tol in ((torch.float32, dict(atol=1e-5, rtol=1e-4)), (torch.float64, dict(atol=1e-10, rtol=1e-9))):
        if dtype == torch.float64 and backend not in ("cpp", "cuda"):
            continue
        args = (x.to(device, dtype), key_idx.to(device), key_val.to(device, dtype), half_window, n_basis,
                lengths.to(device))
        loss, _ = check(backend, args, **tol)
        assert float(loss.min()) > 0.01
        again = run(backend, *args)  # deterministic: no floating-point atomics
        assert torch.equal(again[0], loss)


def test_huge_half_window(backend, device):
    """half_window >= N: every window is the whole sequence (no O(half_window) work)."""
    x, key_idx, key_val, _, n_basis, lengths = edge_case(device)
    big = run(backend, x, key_idx, key_val, 10**12, n_basis, lengths)
    same = run(backend, x, key_idx, key_val, x.shape[1], n_basis, lengths)
    ref = reference.dct_smoothness(x, key_idx, key_val, 10**12, n_basis, lengths)
    for a, b, c in zip(big, same, ref):
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(a, c)


def test_gradcheck_float64(backend, device):
    """loss wrt x; keyframe windows do not contain other keyframes (their rows are zeroed)."""
    if backend not in ("cpp", "cuda"):
        pytest.skip(f"{backend} takes no float64")
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(3, 14, 2, generator=gen, dtype=torch.float64).to(device).requires_grad_(True)
    key_idx = torch.tensor([[1, 10, -1], [13, -1, -1], [-1, -1, -1]], device=device)  # [0,5) [8,13); [7,14)
    key_val = torch.randn(3, 3, 2, generator=gen, dtype=torch.float64).to(device)
    lengths = torch.tensor([14, 14, 9], device=device)
    torch.autograd.gradcheck(lambda t: run(backend, t, key_idx, key_val, 2, 3, lengths)[0], (x,))


def test_loss_backward_uses_grad(backend, device):
    """autograd through the loss gives grad (weighted by the incoming gradient)."""
    x, key_idx, key_val, hw, n_basis, lengths = edge_case(device, torch.float32)
    x.requires_grad_(True)
    loss, grad = run(backend, x, key_idx, key_val, hw, n_basis, lengths)
    w = torch.arange(1.0, 5.0, device=device)
    (gx,) = torch.autograd.grad((loss * w).sum(), x)
    torch.testing.assert_close(gx, w[:, None, None] * grad)


def test_opcheck(backend, device):
    if backend not in ("cpp", "cuda"):
        pytest.skip("opcheck covers the torch.ops.diffkfc ops")
    x, key_idx, key_val, hw, n_basis, lengths = edge_case(device, torch.float32)
    torch.library.opcheck(
        torch.ops.diffkfc.dct_smoothness.default, (x.requires_grad_(True), key_idx, key_val, lengths, hw, n_basis)
    )
    torch.library.opcheck(torch.ops.diffkfc.dct_smoothness.default, (x.detach(), key_idx, key_val, lengths, 40, 1))


def test_reference_op_opcheck_and_backward():
    """The reference path is the custom op diffkfc::dct_smoothness_reference (no hand-written
    autograd.Function): opcheck passes, and autograd through its loss gives the grad it returns."""
    x, key_idx, key_val, hw, n_basis, lengths = edge_case("cpu", torch.float32)
    key_idx = key_idx.long()
    op = torch.ops.diffkfc.dct_smoothness_reference.default
    torch.library.opcheck(op, (x.clone().requires_grad_(True), key_idx, key_val, lengths, hw, n_basis))
    torch.library.opcheck(op, (x.double(), key_idx, key_val.double(), lengths, 40, 1))
    xg = x.clone().requires_grad_(True)
    with ops.backend("reference"):
        loss, grad = ops.dct_smoothness(xg, key_idx, key_val, hw, n_basis, lengths)
    assert loss.requires_grad and not grad.requires_grad
    w = torch.arange(1.0, 1.0 + loss.numel())
    (gx,) = torch.autograd.grad((loss * w).sum(), xg)
    torch.testing.assert_close(gx, w[:, None, None] * grad)
    with torch.inference_mode(), ops.backend("reference"):  # the sampler's loop
        loss_i, grad_i = ops.dct_smoothness(x, key_idx, key_val, hw, n_basis, lengths)
    torch.testing.assert_close(loss_i, loss.detach())
    torch.testing.assert_close(grad_i, grad)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
def test_low_precision_error_bound(backend, device, dtype):
    """STYLE 7: error vs fp32 <= 2x the reference's own error in that precision (+ slack)."""
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(3, 40, 6, generator=gen).to(device=device, dtype=dtype)
    key_idx = torch.tensor([[0, 9, 20, 39], [5, 6, -1, -1], [-1, 30, -1, 1]], device=device)
    key_val = torch.randn(3, 4, 6, generator=gen).to(device=device, dtype=dtype)
    lengths = torch.tensor([40, 25, 33], device=device)
    hi = reference.dct_smoothness(x.float(), key_idx, key_val.float(), 4, 3, lengths)
    low_ref = reference.dct_smoothness(x, key_idx, key_val, 4, 3, lengths)
    low_be = run(backend, x, key_idx, key_val, 4, 3, lengths)
    for name, h, r, b in zip(("loss", "grad"), hi, low_ref, low_be):
        err_ref = (r.float() - h).abs().max().item()
        err_be = (b.float() - h).abs().max().item()
        assert err_be <= 2 * err_ref + 1e-4, f"{name}: {backend} error {err_be:.3g} > 2 x reference {err_ref:.3g}"


def test_errors(backend, device):
    x = torch.randn(2, 10, 3, device=device)
    key_idx = torch.tensor([[0, 4], [9, -1]], device=device)
    key_val = torch.randn(2, 2, 3, device=device)
    lengths = torch.tensor([10, 10], device=device)
    public = [
        ((x[0], key_idx, key_val, 2, 3), ValueError, r"\bx must be \[B, N, D\]"),
        ((x, key_idx[0], key_val, 2, 3), ValueError, r"\bkey_idx must be \[B, K\]"),
        ((x, key_idx.float(), key_val, 2, 3), TypeError, r"\bkey_idx must be an integer"),
        ((x, key_idx, key_val[:, :1], 2, 3), ValueError, r"\bkey_val must be \[B, K, D\]"),
        ((x, key_idx, key_val[..., :2], 2, 3), ValueError, r"\bkey_val feature size 2 != x's 3"),
        ((x, key_idx, key_val, -1, 3), ValueError, r"\bhalf_window must be >= 0"),
        ((x, key_idx, key_val, 2, 0), ValueError, r"\bn_basis must be >= 1"),
        ((x, key_idx + 1, key_val, 2, 3), ValueError, r"\bkey_idx must lie in \[-1, lengths\[b\]\)"),
        ((x, key_idx - 2, key_val, 2, 3), ValueError, r"\bkey_idx must lie in \[-1, lengths\[b\]\)"),
        ((x, key_idx, key_val, 2, 3, torch.tensor([10, 8], device=device)), ValueError, r"\bkey_idx must lie"),
        ((x, key_idx, key_val, 2, 3, torch.tensor([10, 11], device=device)), ValueError, r"\blengths must lie"),
    ]
    for args, exc, match in public:
        with pytest.raises(exc, match=match):
            run(backend, *args)
    if backend not in ("cpp", "cuda"):
        return
    op = torch.ops.diffkfc.dct_smoothness
    direct = [
        ((x[0], key_idx, key_val, lengths, 2, 3), r"\bx must be \[B, N, D\]"),
        ((x, key_idx[0], key_val, lengths, 2, 3), r"\bkey_idx must be \[B, K\]"),
        ((x, key_idx.int(), key_val, lengths, 2, 3), r"\bkey_idx must be int64"),
        ((x, key_idx, key_val[:, :1], lengths, 2, 3), r"\bkey_val must be \[B, K, D\]"),
        ((x, key_idx, key_val[..., :2], lengths, 2, 3), r"\bkey_val"),
        ((x, key_idx, key_val.double(), lengths, 2, 3), r"\bkey_val dtype"),
        ((x, key_idx, key_val, lengths[:1], 2, 3), r"\blengths must be int64 \[B\]"),
        ((x, key_idx, key_val, lengths, -1, 3), r"\bhalf_window must be >= 0"),
        ((x, key_idx, key_val, lengths, 2, 0), r"\bn_basis must be >= 1"),
        ((x, key_idx + 1, key_val, lengths, 2, 3), r"\bkey_idx must lie in \[-1, lengths\[b\]\)"),
        ((x, key_idx - 2, key_val, lengths, 2, 3), r"\bkey_idx must lie in \[-1, lengths\[b\]\)"),
        ((x, key_idx, key_val, lengths + 1, 2, 3), r"\blengths must lie in \[1, N"),
    ]
    for args, match in direct:
        with pytest.raises(RuntimeError, match=match):
            op(*args)
