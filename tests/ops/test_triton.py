"""Triton-specific checks of the dilated mask attention kernels (diffkfc/triton/).

The generic agreement tests live in ``test_dma.py`` (they include the triton backend); this
file covers what is particular to the tiled kernels: shapes at block boundaries, the
band-limited tile loop, padded head sizes, strides, the custom-op registration, and that
the kernels compile for Hopper (sm_90, without a GPU). On the CPU the kernels run under
``TRITON_INTERPRET=1`` with 16×16 tiles; GPU-only checks skip without CUDA.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

import diffkfc.ops as ops
from diffkfc import reference

pytest.importorskip("triton", reason="triton is not installed (pip install 'diffkfc[triton]')")
from diffkfc.triton import dma  # noqa: E402  (with triton present, an import error of the kernels fails)

HAS_CUDA = torch.cuda.is_available()
DEVICE = "cuda" if HAS_CUDA else "cpu"
requires_gpu = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA GPU")
if not HAS_CUDA and os.environ.get("TRITON_INTERPRET") != "1":
    pytest.skip("triton on CPU needs TRITON_INTERPRET=1 (set by tests/conftest.py)", allow_module_level=True)


def _inputs(b, h, n, dh, dtype=torch.float32, p_valid=0.5, seed=0, device=DEVICE, empty_rows=(0,)):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(b, h, n, dh, generator=g).to(device=device, dtype=dtype) for _ in range(3))
    valid = torch.rand(b, n, generator=g) < p_valid
    for r in empty_rows:
        if r < b:
            valid[r] = False
    return q, k, v, valid.to(device)


def _reference(q, k, v, valid, window, scale, grad):
    """float64 reference output and gradients."""
    q, k, v = (t.detach().double().requires_grad_(True) for t in (q, k, v))
    out = reference.dilated_mask_attention(q, k, v, valid, window, scale)
    dq, dk, dv = torch.autograd.grad(out, (q, k, v), grad.double())
    return out, dq, dk, dv


def _triton(q, k, v, valid, window, scale, grad):
    q, k, v = (t.detach().requires_grad_(True) for t in (q, k, v))
    out = dma.dilated_mask_attention(q, k, v, valid, window, scale)
    dq, dk, dv = torch.autograd.grad(out, (q, k, v), grad)
    return out, dq, dk, dv


def _check(q, k, v, valid, window, atol=2e-5):
    scale = q.shape[-1] ** -0.5
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(1)).to(q.device, q.dtype)
    got = _triton(q, k, v, valid, window, scale, grad)
    want = _reference(q, k, v, valid, window, scale, grad)
    for name, a, b in zip(("out", "dq", "dk", "dv"), got, want):
        assert a.dtype == q.dtype and a.shape == q.shape, name
        assert torch.isfinite(a).all(), f"{name} has non-finite values"
        err = (a.double() - b).abs().max().item()
        assert err <= atol, f"{name}: max error {err:.3g} > {atol:.3g} (window={window}, shape={tuple(q.shape)})"
    return got


# ----------------------------------------------------------------------------- block boundaries

# (B, H, N, Dh, window): tiles are 16 × 16 under the interpreter, 16..128 on the GPU.
BOUNDARY_CASES = [
    (2, 2, 37, 32, 3),    # N not a multiple of the block, a partial last tile
    (1, 2, 5, 16, 2),     # N < block
    (2, 1, 1, 16, 0),     # a single frame
    (1, 2, 48, 64, 16),   # window exactly one tile
    (1, 1, 48, 16, 15),   # window one short of a tile edge
    (1, 1, 48, 16, 17),   # window one past a tile edge
    (2, 1, 40, 80, 7),    # Dh = 80: padded to 128 with masked columns
    (1, 1, 33, 24, 32),   # global (window = N - 1), Dh = 24 padded to 32
    (1, 1, 64, 16, 0),    # window 0: only the diagonal
]


@pytest.mark.parametrize("b,h,n,dh,window", BOUNDARY_CASES)
def test_block_boundaries_match_reference(b, h, n, dh, window):
    q, k, v, valid = _inputs(b, h, n, dh, seed=n + dh + window)
    _check(q, k, v, valid, window)


@pytest.mark.parametrize("tiles", [dict(fwd=(32, 16, 4, 1), dq=(16, 32, 4, 1), dkdv=(32, 16, 2, 2)),
                                   dict(fwd=(16, 64, 1, 1))])
def test_tile_override_is_used_and_matches_reference(tiles):
    """The tiles benchmarks/tune_triton.py tries: other block shapes than the default give
    the same result (and are really used: _blocks returns them inside the block only)."""
    q, k, v, valid = _inputs(2, 1, 45, 16, seed=3)
    default = tuple(dma._blocks("fwd", q, 16, 3))
    with dma.tile_override(**tiles):
        for kind, tile in tiles.items():
            assert tuple(dma._blocks(kind, q, 16, 3)) == tile
        _check(q, k, v, valid, 3)
        _check(q, k, v, valid, 44)
    assert tuple(dma._blocks("fwd", q, 16, 3)) == default != tiles["fwd"]  # restored
    with pytest.raises(ValueError, match="kinds must be among"):
        with dma.tile_override(bwd=(16, 16, 4, 1)):
            pass
    with pytest.raises(ValueError, match="power-of-two"):
        with dma.tile_override(fwd=(24, 16, 4, 1)):
            pass


@pytest.mark.parametrize("window", [1, 15, 16, 17, 31, 32])
def test_band_edge_keys_are_visited(window):
    """Only the two keys at distance exactly ``window`` are valid for most queries: they sit
    in the first/last key tile the loop must visit, so a tile range one short shows up."""
    n, dh = 80, 16
    q, k, v, _ = _inputs(1, 1, n, dh, seed=window)
    idx = torch.arange(n)
    for i0 in (5, 16, 40):  # queries inside and on a tile boundary
        valid = ((idx == i0 - window) | (idx == i0 + window))[None].to(q.device)
        out, *_ = _check(q, k, v, valid, window)
        assert out[0, 0, i0].abs().sum() > 0  # query i0 sees exactly those keys


@pytest.mark.parametrize("window", [2, 17, 44])
def test_keys_ahead_gives_the_same_result(window, monkeypatch):
    """The key bias loaded one iteration ahead (``AHEAD``, the default) and in its own
    iteration (``DIFFKFC_TRITON_AHEAD=0``) give bit-identical outputs and gradients: band
    loops that start past the first tile, a partial last tile, and rows without keys."""
    q, k, v, valid = _inputs(2, 2, 45, 16, seed=window, p_valid=0.3)
    scale = 16 ** -0.5
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(9)).to(q.device)
    monkeypatch.setenv("DIFFKFC_TRITON_AHEAD", "1")
    ahead = _triton(q, k, v, valid, window, scale, grad)
    monkeypatch.setenv("DIFFKFC_TRITON_AHEAD", "0")
    inline = _triton(q, k, v, valid, window, scale, grad)
    for name, a, b in zip(("out", "dq", "dk", "dv"), ahead, inline):
        assert torch.equal(a, b), name
    monkeypatch.setenv("DIFFKFC_TRITON_AHEAD", "2")
    with pytest.raises(ValueError, match="DIFFKFC_TRITON_AHEAD"):
        _triton(q, k, v, valid, window, scale, grad)


def test_random_masks_with_empty_rows():
    """Random masks per batch (sparse, dense, empty): empty rows give exactly zero and zero grad."""
    b, h, n, dh = 4, 2, 45, 32
    q, k, v, _ = _inputs(b, h, n, dh, seed=3)
    g = torch.Generator().manual_seed(4)
    valid = torch.stack([
        torch.zeros(n, dtype=torch.bool),
        torch.rand(n, generator=g) < 0.05,
        torch.rand(n, generator=g) < 0.5,
        torch.ones(n, dtype=torch.bool),
    ]).to(q.device)
    window = 4
    out, dq, dk, dv = _check(q, k, v, valid, window)
    assert (out[0] == 0).all() and (dq[0] == 0).all() and (dk[0] == 0).all() and (dv[0] == 0).all()
    has_key = reference.band_mask(valid, window).any(-1)  # [B, 1, N]
    assert (out.abs().sum(-1)[~has_key.expand(b, h, n)] == 0).all()
    assert (dq.abs().sum(-1)[~has_key.expand(b, h, n)] == 0).all()
    # invalid keys get zero dk, dv
    assert (dk.abs().sum(-1)[~valid[:, None].expand(b, h, n)] == 0).all()


# ----------------------------------------------------------------------------- dtypes, strides


def _err(a, b):
    return (a.double() - b.double()).abs().max().item()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_error_within_twice_reference(dtype):
    """STYLE item 7: error vs a float64 reference at most 2× that of the same-precision
    reference (plus a small floor for the rounding of the outputs themselves)."""
    b, h, n, dh, window = 2, 2, 40, 64, 5
    q, k, v, valid = _inputs(b, h, n, dh, seed=5)
    scale = dh ** -0.5
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(6)).to(q.device)
    exact = _reference(q, k, v, valid, window, scale, grad)
    lo = [t.to(dtype) for t in (q, k, v)]
    ql, kl, vl = (t.detach().clone().requires_grad_(True) for t in lo)
    ref_lo = reference.dilated_mask_attention(ql, kl, vl, valid, window, scale)
    same_prec = [ref_lo, *torch.autograd.grad(ref_lo, (ql, kl, vl), grad.to(q.device, dtype))]
    got = _triton(*lo, valid, window, scale, grad.to(q.device, dtype))
    floor = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2}[dtype]
    for name, a, r, e in zip(("out", "dq", "dk", "dv"), got, same_prec, exact):
        assert a.dtype == dtype
        assert _err(a, e) <= 2 * _err(r, e) + floor, name


def test_float64_gradcheck():
    b, h, n, dh = 1, 2, 19, 16
    q, k, v, valid = _inputs(b, h, n, dh, dtype=torch.float64, seed=7, empty_rows=())
    valid[0, :6] = False  # queries 0..3 have no key
    qkv = [t.requires_grad_(True) for t in (q, k, v)]
    assert torch.autograd.gradcheck(
        lambda a, c, d: dma.dilated_mask_attention(a, c, d, valid, 2, 0.3), qkv, fast_mode=True
    )


def test_any_strides_and_expanded_grad():
    """Transposed q, sliced k (row stride > Dh), v with non-unit last stride, and an
    expanded (stride 0) grad_out all read through the strides passed to the kernels."""
    b, h, n, dh, window = 2, 2, 30, 16, 5
    g = torch.Generator().manual_seed(8)
    q = torch.randn(b, n, h, dh, generator=g).to(DEVICE).transpose(1, 2)
    k = torch.randn(b, h, n, 2 * dh + 3, generator=g).to(DEVICE)[..., 3 : 3 + dh]
    v = torch.randn(b, h, dh, n, generator=g).to(DEVICE).transpose(2, 3)
    valid = (torch.rand(b, n, generator=g) < 0.6).to(DEVICE)
    assert not (q.is_contiguous() or k.is_contiguous() or v.is_contiguous()) and v.stride(-1) != 1
    _check(q, k, v, valid, window)
    grad = torch.ones(1, 1, 1, dh, device=DEVICE).expand(b, h, n, dh)
    got = _triton(q, k, v, valid, window, dh ** -0.5, grad)
    want = _reference(q, k, v, valid, window, dh ** -0.5, grad.contiguous())
    for a, w in zip(got, want):
        assert _err(a, w) <= 2e-5


def test_public_op_routes_to_triton():
    q, k, v, valid = _inputs(1, 1, 20, 16, seed=9)
    with ops.backend("triton"):
        out = ops.dilated_mask_attention(q, k, v, valid, 100)  # window clamped to N - 1
    want = reference.dilated_mask_attention(q, k, v, valid, 19)
    assert _err(out, want) <= 2e-5


# ----------------------------------------------------------------------------- registration


def test_opcheck_forward_and_backward():
    q, k, v, valid = _inputs(1, 2, 21, 16, seed=10)
    q.requires_grad_(True)
    k.requires_grad_(True)
    v.requires_grad_(True)
    torch.library.opcheck(torch.ops.diffkfc.dma_triton_forward.default, (q, k, v, valid, 3, 0.25))
    out, lse = torch.ops.diffkfc.dma_triton_forward(q, k, v, valid, 3, 0.25)
    assert lse.dtype == torch.float32 and lse.shape == q.shape[:3]
    args = (torch.randn_like(out), q.detach(), k.detach(), v.detach(), valid, out.detach(), lse.detach(), 3, 0.25)
    torch.library.opcheck(torch.ops.diffkfc.dma_triton_backward.default, args)


def test_lse_is_base2_and_minus_inf_without_keys():
    q, k, v, valid = _inputs(2, 1, 24, 16, seed=11)
    window, scale = 3, 0.25
    _, lse2 = torch.ops.diffkfc.dma_triton_forward(q, k, v, valid, window, scale)
    s = (q.double() @ k.double().transpose(-1, -2)) * scale
    s = s.masked_fill(~reference.band_mask(valid, window), float("-inf"))
    want = torch.logsumexp(s, -1) / torch.log(torch.tensor(2.0, dtype=torch.float64))
    assert torch.equal(torch.isinf(lse2), torch.isinf(want))
    fin = torch.isfinite(want)
    assert (lse2.double()[fin] - want[fin]).abs().max() <= 1e-5
    assert (lse2[0] == float("-inf")).all()


def test_mask_bytes_view_only_eager():
    """Eager, the bool mask reaches the kernels as an int8 view (no conversion kernel); traced
    (the fake tensors of torch.compile's op tracing), a conversion, since Inductor cannot
    lower a bool -> int8 view (it failed so under fullgraph compile on an H200)."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    valid = torch.tensor([[True, False, True]])
    eager = dma._mask_bytes(valid)
    assert eager.dtype == torch.int8 and torch._C._is_alias_of(valid, eager) and eager.tolist() == [[1, 0, 1]]
    with FakeTensorMode() as mode:
        fake = mode.from_tensor(valid)
        traced = dma._mask_bytes(fake)
        assert torch._C._is_alias_of(fake, fake.view(torch.int8))  # the check sees views of fakes too
    assert traced.dtype == torch.int8 and not torch._C._is_alias_of(fake, traced)


@pytest.mark.parametrize("window", [2, 255])
def test_band_limits_the_work(window):
    """A narrow band reads only the key tiles that reach each query tile (and the backward's
    dk / dv only the query tiles that reach each key tile). With 16 × 16 tiles, window 2 and
    256 tokens the first query tile's loop covers keys [0, 32) and the first key tile's
    queries [0, 32): values, queries and output gradients poisoned with NaN beyond that
    leave those tiles' results finite. The global window reads them (NaN): the check can fail."""
    n, reach, tile = 256, 32, 16
    q, k, v, valid = _inputs(1, 1, n, 16, seed=12, p_valid=1.0, empty_rows=())
    q, k, v = (t.requires_grad_(True) for t in (q, k, v))
    poisoned = torch.arange(n, device=q.device)[:, None] >= reach
    nan = torch.tensor(float("nan"), device=q.device)
    blocks = (tile, tile, 4, 1)
    with dma.tile_override(fwd=blocks, dq=blocks, dkdv=blocks):
        # forward and dq: the first query tile against values poisoned beyond its keys
        out = dma.dilated_mask_attention(q, k, torch.where(poisoned, nan, v), valid, window, 0.25)
        (dq,) = torch.autograd.grad(out[..., :tile, :].sum(), (q,))
        # dk / dv: the first key tile against queries and output gradients poisoned beyond its queries
        out2 = dma.dilated_mask_attention(torch.where(poisoned, nan, q), k, v, valid, window, 0.25)
        grad = torch.where(poisoned, nan, torch.ones_like(out2))
        dk, dv = torch.autograd.grad(out2, (k, v), grad)
    first = [t[..., :tile, :] for t in (out, dq, dk, dv)]
    if window < reach - tile:
        assert all(torch.isfinite(t).all() for t in first)
    else:
        assert all(torch.isnan(t).all() for t in first)


# ----------------------------------------------------------------------------- compiled for Hopper


def _nvidia_tools() -> bool:
    """Whether the triton wheel ships ptxas and cuobjdump (what the AOT report needs); a
    compile error with the tools present is a failure, not a skip."""
    try:
        import triton.backends.nvidia as nv
    except ImportError:
        return False
    bin_dir = os.path.join(os.path.dirname(nv.__file__), "bin")
    return all(os.path.exists(os.path.join(bin_dir, t)) for t in ("ptxas", "cuobjdump"))


def _aot(args):
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["PYTHONWARNINGS"] = "ignore"
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-m", "diffkfc.triton._aot", *args], capture_output=True, text=True,
                         env=env, timeout=300)
    if res.returncode != 0 and not _nvidia_tools():
        pytest.skip(f"no ptxas / cuobjdump in the triton wheel: {res.stderr[-300:]}")
    assert res.returncode == 0, res.stderr[-3000:]
    return [line for line in res.stdout.splitlines() if line.strip()]


def test_kernels_compile_for_sm90_with_wgmma_and_no_spills():
    """Compiles (no GPU needed) the half-precision kernels at Dh = 64 for H100/H200: each
    uses wgmma (HGMMA in the SASS) and spills no registers; float64 compiles (FMA)."""
    lines = _aot(["--arch", "90", "--dtype", "float16", "--dh", "64", "--window", "2", "64", "--kind", "fwd", "dq", "dkdv"])
    lines += _aot(["--arch", "90", "--dtype", "bfloat16", "--dh", "128", "--window", "64"])
    # the global window (N = 196: window 195, the band test compiled out) and a head size
    # that is not a power of two (Dh 24 in 32-wide tiles: the head-dim masks stay)
    lines += _aot(["--arch", "90", "--dtype", "bfloat16", "--dh", "64", "24", "--window", "195", "--kind", "fwd",
                   "dq", "dkdv"])
    assert len(lines) == 16, lines
    for line in lines:
        if not line.startswith("pre"):
            assert "HGMMA" in line, line
        assert "spill=0" in line, line
    # torch.compile (Inductor) launches the kernels with the float scales typed fp64: the
    # kernels must still compile (the softmax state stays in the accumulator dtype).
    lines = _aot(["--arch", "90", "--dtype", "float16", "float32", "--dh", "64", "--window", "8",
                  "--kind", "fwd", "dq", "dkdv", "--scale-type", "fp64"])
    assert len(lines) == 6 and all("HGMMA" in line for line in lines), lines
    # float64 (gradcheck only) avoids tl.dot, whose DMMA form Triton 3.6 fails to lower
    # on sm_90: it must compile, on the FMA units.
    lines = _aot(["--arch", "90", "--dtype", "float64", "--dh", "16", "--window", "2", "--kind", "fwd", "dq", "dkdv"])
    assert len(lines) == 3 and all("FMA" in line for line in lines), lines


def test_dropout_kernels_compile_for_sm90_with_wgmma_and_no_spills():
    """The attention-dropout variants (both random streams: 4 float uniforms or 8 16-bit
    numbers a Philox call) at the training attention's shape, global window, bf16 Dh 64."""
    lines = _aot(["--arch", "90", "--dtype", "bfloat16", "--dh", "64", "--window", "195", "--kind", "fwd", "dq",
                  "dkdv", "--dropout", "--draws", "4", "8"])
    assert len(lines) == 9 and sum("+drop8" in line for line in lines) == 3, lines
    for line in lines:
        assert "HGMMA" in line and "spill=0" in line, line


# ----------------------------------------------------------------------------- GPU only


@requires_gpu
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
@pytest.mark.parametrize("dh", [16, 32, 64, 128])
def test_gpu_large_shapes(dtype, dh):
    b, h, n = 4, 8, 1031
    for window in (2, 64, n - 1):
        q, k, v, valid = _inputs(b, h, n, dh, dtype=dtype, seed=dh + window, p_valid=0.3)
        scale = dh ** -0.5
        grad = torch.randn_like(q)
        got = _triton(q, k, v, valid, window, scale, grad)
        want = _reference(q.float(), k.float(), v.float(), valid, window, scale, grad.float())
        tol = {torch.float16: 2e-2, torch.bfloat16: 6e-2, torch.float32: 2e-4}[dtype]
        for name, a, w in zip(("out", "dq", "dk", "dv"), got, want):
            assert torch.isfinite(a).all(), name
            scale_ = w.abs().max().item() + 1e-6
            assert _err(a, w) / scale_ <= tol, (name, window)


@requires_gpu
def test_gpu_int64_offsets():
    """Element offsets past 2³¹: q, k, v are column slices of one 2.1·10⁹-element (4.3 GB)
    buffer, so the last rows of batch 1 lie beyond the int32 range."""
    b, h, n, dh, row = 2, 1, 4096, 64, 262208
    base = torch.empty(b, h, n, row, device="cuda", dtype=torch.float16)
    q, k, v = (base[..., i * dh : (i + 1) * dh] for i in range(3))
    for t in (q, k, v):
        t.normal_()
    assert (b - 1) * base.stride(0) + (n - 1) * base.stride(2) + 3 * dh > 2**31
    valid = torch.rand(b, n, device="cuda") < 0.5
    out = dma.dilated_mask_attention(q, k, v, valid, 8, dh ** -0.5)
    want = reference.dilated_mask_attention(q.float(), k.float(), v.float(), valid, 8, dh ** -0.5)
    assert _err(out[1, :, -64:], want[1, :, -64:]) <= 2e-2
    assert _err(out, want) <= 2e-2
    del base


@requires_gpu
def test_gpu_torch_compile_fullgraph():
    q, k, v, valid = _inputs(2, 4, 300, 64, dtype=torch.float16, seed=13)
    q, k, v = (t.requires_grad_(True) for t in (q, k, v))
    f = torch.compile(lambda a, b, c: dma.dilated_mask_attention(a, b, c, valid, 8, 0.125), fullgraph=True)
    out = f(q, k, v)
    out.float().square().sum().backward()
    want = reference.dilated_mask_attention(q.float(), k.float(), v.float(), valid, 8, 0.125)
    assert _err(out, want) <= 2e-2
    assert q.grad is not None and torch.isfinite(q.grad).all()


@requires_gpu
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("n", [130, 196, 256])
def test_gpu_many_heads_global_forward_tile(dtype, n):
    """At 512 or more batch·heads the global-window forward takes 128-row tiles with the key
    bias loaded ahead (dma._blocks / dma._ahead): it must match the reference, padding rows
    of the last query tile and invalid keys included."""
    b, h, dh = 64, 8, 64
    q, k, v, valid = _inputs(b, h, n, dh, dtype=dtype, seed=n, p_valid=0.6)
    cfg = dma._blocks("fwd", q, dh, n - 1)
    assert tuple(cfg) == (128, 32, 4, 3) and dma._ahead("fwd", cfg)
    out = dma.dilated_mask_attention(q, k, v, valid, n - 1, dh ** -0.5)
    want = reference.dilated_mask_attention(q.float(), k.float(), v.float(), valid, n - 1, dh ** -0.5)
    tol = {torch.float16: 2e-2, torch.bfloat16: 6e-2}[dtype]
    assert _err(out, want) / (want.abs().max().item() + 1e-6) <= tol
    small = dma._blocks("fwd", q[:8], dh, n - 1)  # 64 batch·heads: the 64-row tiles, nothing ahead
    assert tuple(small) == (64, 32, 4, 3) and not dma._ahead("fwd", small)
