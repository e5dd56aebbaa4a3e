"""The LOCAL CUDA DMA kernels (the default; ``DIFFKFC_CUDA_DMA_LOCAL=0`` turns them off;
csrc/cuda/dma_kernel.cu): each block compacts its band's valid keys from the mask itself
instead of reading the scan kernel's cnt / pos. They visit the same keys in the same order
and tiles as the scan-based kernels, so outputs and gradients must be bit-identical to
them, and match the reference.
GPU only (the kernels are compile-checked everywhere by test_cuda_build.py).
"""
from __future__ import annotations

import pytest
import torch

import diffkfc.ops as ops
from diffkfc.testing import has_cuda_backend

from .test_dma import check_forward_backward, make_qkv, make_valid

pytestmark = [pytest.mark.op("dilated_mask_attention"),
              pytest.mark.skipif(not has_cuda_backend(), reason="needs a CUDA GPU and the cuda backend")]


def _outputs(q, k, v, valid, window, g):
    q, k, v = (t.detach().requires_grad_(True) for t in (q, k, v))
    with ops.backend("cuda"):
        out = ops.dilated_mask_attention(q, k, v, valid, window)
    return [out, *torch.autograd.grad(out, (q, k, v), g)]


def _assert_switch_changes_no_bit(monkeypatch, variable, q, k, v, valid, windows, g):
    """Outputs and gradients with the environment switch ``variable`` at 1 equal those at 0."""
    for window in windows:
        monkeypatch.setenv(variable, "0")
        off = _outputs(q, k, v, valid, window, g)
        monkeypatch.setenv(variable, "1")
        on = _outputs(q, k, v, valid, window, g)
        for name, a, b in zip(("out", "dq", "dk", "dv"), on, off):
            assert torch.equal(a, b), (f"{name} differs with {variable}=1 at window {window}: "
                                       f"max {(a.float() - b.float()).abs().max()}")


# Dh 64 (32 rows per block: the band fits 256 threads up to w = 112), Dh 16 (the generic
# path, 8 rows: w <= 124), Dh 128 (16 rows: w <= 120); 113 / 125 / 121 fall back.
@pytest.mark.parametrize("dh,windows", [(64, (0, 2, 8, 32, 112, 113)), (16, (3, 124, 125)), (128, (2, 120, 121))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("mode", ["sparse", "half", "all", "none"])
def test_local_kernels_equal_the_default_ones(monkeypatch, dh, windows, dtype, mode):
    gen = torch.Generator().manual_seed(dh + len(mode))
    shape = (3, 2, 196, dh)
    q, k, v = (make_qkv(shape, "contiguous", gen, dtype, "cuda") for _ in range(3))
    valid = make_valid([mode, "edges", "one"], 196, gen, "cuda")
    g = torch.randn(shape, generator=gen).to(device="cuda", dtype=dtype)
    _assert_switch_changes_no_bit(monkeypatch, "DIFFKFC_CUDA_DMA_LOCAL", q, k, v, valid, windows, g)


@pytest.mark.parametrize("window", [0, 1, 2, 8, 30])
@pytest.mark.parametrize("n", [1, 5, 33, 200])
def test_local_kernels_match_the_reference(monkeypatch, window, n):
    """Against the float64 reference, short and long rows (bands cut by both ends)."""
    monkeypatch.setenv("DIFFKFC_CUDA_DMA_LOCAL", "1")
    gen = torch.Generator().manual_seed(n * 31 + window)
    for dh in (8, 64):
        q, k, v = (make_qkv((2, 2, n, dh), "contiguous", gen, torch.float32, "cuda") for _ in range(3))
        valid = make_valid(["sparse", "half"], n, gen, "cuda")
        check_forward_backward("cuda", q, k, v, valid, window)


@pytest.mark.parametrize("dh,windows", [(64, (0, 2, 8, 32, 112)), (16, (3, 124)), (128, (2, 120))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("mode", ["sparse", "all", "none"])
def test_overlapped_dq_kernel_equals_the_default_one(monkeypatch, dh, windows, dtype, mode):
    """``DIFFKFC_CUDA_DQ_OVERLAP=1``: the LOCAL dq kernel issues its first key tile's copy
    before reducing delta; the same operations in the same order, so bit-identical."""
    gen = torch.Generator().manual_seed(7 * dh + len(mode))
    shape = (3, 2, 196, dh)
    q, k, v = (make_qkv(shape, "contiguous", gen, dtype, "cuda") for _ in range(3))
    valid = make_valid([mode, "edges", "one"], 196, gen, "cuda")
    g = torch.randn(shape, generator=gen).to(device="cuda", dtype=dtype)
    monkeypatch.setenv("DIFFKFC_CUDA_DMA_LOCAL", "1")
    _assert_switch_changes_no_bit(monkeypatch, "DIFFKFC_CUDA_DQ_OVERLAP", q, k, v, valid, windows, g)


@pytest.mark.parametrize("local", ["1", "0"], ids=["local", "scan"])
@pytest.mark.parametrize("dh,windows", [(64, (0, 2, 8, 32, 112, 195)), (16, (3, 124)), (128, (2, 120))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("mode", ["sparse", "half", "none"])
def test_dkdv_kernel_skipping_keyless_queries_equals_the_default_one(monkeypatch, local, dh, windows, dtype, mode):
    """``DIFFKFC_CUDA_DKDV_SKIP=1``: the dk / dv kernel copies and visits only the query rows
    that have a key (finite lse); the others add exact zeros, so bit-identical, on the LOCAL
    and the scan-based kernels (a global window included)."""
    gen = torch.Generator().manual_seed(11 * dh + len(mode))
    shape = (3, 2, 196, dh)
    q, k, v = (make_qkv(shape, "contiguous", gen, dtype, "cuda") for _ in range(3))
    valid = make_valid([mode, "edges", "one"], 196, gen, "cuda")
    g = torch.randn(shape, generator=gen).to(device="cuda", dtype=dtype)
    monkeypatch.setenv("DIFFKFC_CUDA_DMA_LOCAL", local)
    _assert_switch_changes_no_bit(monkeypatch, "DIFFKFC_CUDA_DKDV_SKIP", q, k, v, valid, windows, g)


@pytest.mark.parametrize("window", [0, 2, 8, 30])
def test_dkdv_kernel_skipping_keyless_queries_matches_the_reference(monkeypatch, window):
    monkeypatch.setenv("DIFFKFC_CUDA_DKDV_SKIP", "1")
    gen = torch.Generator().manual_seed(window + 5)
    for n in (5, 200):
        q, k, v = (make_qkv((2, 2, n, 64), "contiguous", gen, torch.float32, "cuda") for _ in range(3))
        check_forward_backward("cuda", q, k, v, make_valid(["sparse", "half"], n, gen, "cuda"), window)


@pytest.mark.parametrize("local", ["1", "0"], ids=["local", "scan"])
@pytest.mark.parametrize("dh,n,windows", [(64, 196, (0, 2, 8, 32, 112, 195)), (64, 256, (1, 8, 255)),
                                          (64, 257, (2,)), (32, 100, (3, 40)), (128, 196, (2, 120)),
                                          (16, 196, (3,))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("mode", ["sparse", "half", "all", "none"])
def test_sparse_backward_kernels_equal_the_default_ones(monkeypatch, local, dh, n, windows, dtype, mode):
    """``DIFFKFC_CUDA_BWD_SPARSE=1``: the dq and dk / dv kernels that compact the whole row
    (N <= 256, Dh 32 / 64 / 128, w <= 32; N 257, Dh 16 and wider windows take the tile kernels) visit the same keys and
    queries in the same order with the same operations, so bit-identical, on the LOCAL and the
    scan-based default kernels; rows with no valid token and all-valid rows included."""
    gen = torch.Generator().manual_seed(13 * dh + n + len(mode))
    shape = (3, 2, n, dh)
    q, k, v = (make_qkv(shape, "contiguous", gen, dtype, "cuda") for _ in range(3))
    valid = make_valid([mode, "edges", "one"], n, gen, "cuda")
    g = torch.randn(shape, generator=gen).to(device="cuda", dtype=dtype)
    monkeypatch.setenv("DIFFKFC_CUDA_DMA_LOCAL", local)
    _assert_switch_changes_no_bit(monkeypatch, "DIFFKFC_CUDA_BWD_SPARSE", q, k, v, valid, windows, g)


@pytest.mark.parametrize("window", [0, 2, 8, 30])
@pytest.mark.parametrize("dh", [32, 64, 128])
def test_sparse_backward_kernels_match_the_reference(monkeypatch, window, dh):
    monkeypatch.setenv("DIFFKFC_CUDA_BWD_SPARSE", "1")
    gen = torch.Generator().manual_seed(window + dh)
    for n in (1, 5, 200, 256):
        q, k, v = (make_qkv((2, 2, n, dh), "contiguous", gen, torch.float32, "cuda") for _ in range(3))
        check_forward_backward("cuda", q, k, v, make_valid(["sparse", "half"], n, gen, "cuda"), window)


@pytest.mark.parametrize("dh,n,windows", [(64, 196, (0, 2, 8, 32, 112, 195)), (64, 256, (1, 8, 255)),
                                          (64, 257, (2,)), (32, 100, (3, 40)), (128, 196, (2, 120)),
                                          (16, 196, (3,))])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("mode", ["sparse", "half", "all", "none"])
def test_sparse_forward_kernel_equals_the_default_one(monkeypatch, dh, n, windows, dtype, mode):
    """``DIFFKFC_CUDA_FWD_SPARSE`` (the default; ``0`` = the tile kernel): the forward that compacts the whole row visits each
    query's keys in the tile kernel's order with its online softmax, so outputs (and the lse the
    backward reads, hence the gradients) are bit-identical; N 257, Dh 16 and w > 32 take the tile kernel.
    In bf16 its rows with more than a quarter of their frames valid ("half", "all") run the tile
    kernel's loop inside it, the others ("sparse", "none", "edges", "one") its item loop."""
    gen = torch.Generator().manual_seed(17 * dh + n + len(mode))
    shape = (3, 2, n, dh)
    q, k, v = (make_qkv(shape, "contiguous", gen, dtype, "cuda") for _ in range(3))
    valid = make_valid([mode, "edges", "one"], n, gen, "cuda")
    g = torch.randn(shape, generator=gen).to(device="cuda", dtype=dtype)
    _assert_switch_changes_no_bit(monkeypatch, "DIFFKFC_CUDA_FWD_SPARSE", q, k, v, valid, windows, g)


@pytest.mark.parametrize("window", [0, 2, 8, 30])
def test_sparse_forward_kernel_matches_the_reference(monkeypatch, window):
    monkeypatch.setenv("DIFFKFC_CUDA_FWD_SPARSE", "1")
    gen = torch.Generator().manual_seed(window + 23)
    for n in (1, 5, 200, 256):
        q, k, v = (make_qkv((2, 2, n, 64), "contiguous", gen, torch.float32, "cuda") for _ in range(3))
        check_forward_backward("cuda", q, k, v, make_valid(["sparse", "half"], n, gen, "cuda"), window)
