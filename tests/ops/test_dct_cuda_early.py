"""The tiled CUDA DCT kernel's variants (csrc/cuda/dct_kernel.cu): the early zero rows
(``DIFFKFC_CUDA_DCT_EARLY=1``, ``EARLY``: the rows no window covers are written before the
window loads instead of after), the 4-coefficient kernel for ``n_basis <= 4``
(``DIFFKFC_CUDA_DCT_FEW=1``) and the kernel with fewer shared-memory accesses
(``DIFFKFC_CUDA_DCT_LEAN=1``, windows of at most 12 rows, N <= 256; other shapes fall back to
the default kernel; the default since 2026-12-17, ``DIFFKFC_CUDA_DCT_LEAN=0`` turns it off).
The first two are compared with the tile kernel (``DIFFKFC_CUDA_DCT_LEAN=0``). Every value is computed in the same
order, so loss and gradient must be bit-identical to the default kernel's, and match the reference.
GPU only (the kernel is compile-checked everywhere by test_cuda_build.py).
"""
from __future__ import annotations

import pytest
import torch

import diffkfc.ops as ops
from diffkfc.testing import has_cuda_backend
from diffkfc import reference

pytestmark = [pytest.mark.op("dct_smoothness"),
              pytest.mark.skipif(not has_cuda_backend(), reason="needs a CUDA GPU and the cuda backend")]


def _inputs(b, n, d, k, gen, dtype):
    x = torch.randn(b, n, d, generator=gen)
    lengths = torch.randint(1, n + 1, (b,), generator=gen)
    key_idx = (torch.rand(b, k, generator=gen) * lengths[:, None]).long()
    key_idx[0, :] = -1  # a row with no keyframes
    if b > 2:
        key_idx[2, : k // 2] = key_idx[2, 0].item()  # repeated keyframes: overlapping windows
        key_idx[1, -1] = -1
    key_val = torch.randn(b, k, d, generator=gen)
    return [t.to("cuda") for t in (x.to(dtype), key_idx, key_val.to(dtype), lengths)]


def _run(x, key_idx, key_val, lengths, hw, nb):
    with ops.backend("cuda"):
        return ops.dct_smoothness(x, key_idx, key_val, hw, nb, lengths)


def _variant_matches(monkeypatch, variable, dtype, seed, b, n, d, k, hw, nb):
    """The kernel with ``variable=1`` gives the kernel's with ``variable=0`` loss and
    gradient bit for bit, and both match the reference."""
    gen = torch.Generator().manual_seed(seed)
    x, key_idx, key_val, lengths = _inputs(b, n, d, k, gen, dtype)
    monkeypatch.setenv(variable, "0")
    loss0, grad0 = _run(x, key_idx, key_val, lengths, hw, nb)
    monkeypatch.setenv(variable, "1")
    grad_poison = torch.full_like(grad0, float("nan"))  # the allocator may hand this memory back
    del grad_poison
    loss1, grad1 = _run(x, key_idx, key_val, lengths, hw, nb)
    assert torch.equal(loss1, loss0)
    assert torch.equal(grad1, grad0)
    ref_loss, ref_grad = reference.dct_smoothness(x.double().cpu(), key_idx.cpu(), key_val.double().cpu(), hw, nb,
                                                  lengths.cpu())
    tol = 1e-10 if dtype == torch.float64 else (1e-5 if dtype == torch.float32 else 2e-2)
    assert torch.allclose(loss1.double().cpu(), ref_loss, rtol=tol, atol=tol)
    assert torch.allclose(grad1.double().cpu(), ref_grad, rtol=tol, atol=tol)


DTYPES = pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64], ids=["fp32", "bf16", "fp64"])


@DTYPES
@pytest.mark.parametrize("b,n,d,k,hw,nb", [(5, 196, 263, 10, 5, 4), (4, 40, 33, 3, 2, 3), (3, 7, 31, 4, 5, 16),
                                           (6, 1, 5, 2, 0, 1), (3, 120, 64, 1, 10, 4)])
def test_early_zero_rows_equal_the_default_kernel(monkeypatch, dtype, b, n, d, k, hw, nb):
    monkeypatch.setenv("DIFFKFC_CUDA_DCT_LEAN", "0")
    _variant_matches(monkeypatch, "DIFFKFC_CUDA_DCT_EARLY", dtype, b * 1000 + n + d, b, n, d, k, hw, nb)


@DTYPES
@pytest.mark.parametrize("b,n,d,k,hw,nb", [(5, 196, 263, 10, 5, 4), (4, 40, 33, 3, 2, 3), (6, 1, 5, 2, 0, 1),
                                           (3, 120, 64, 1, 10, 4), (3, 50, 40, 4, 5, 7)])
def test_few_basis_kernel_equals_the_general_one(monkeypatch, dtype, b, n, d, k, hw, nb):
    monkeypatch.setenv("DIFFKFC_CUDA_DCT_LEAN", "0")
    _variant_matches(monkeypatch, "DIFFKFC_CUDA_DCT_FEW", dtype, b * 7 + n + d, b, n, d, k, hw, nb)


@DTYPES
@pytest.mark.parametrize("b,n,d,k,hw,nb", [(5, 196, 263, 10, 5, 4), (4, 40, 33, 3, 2, 3), (6, 1, 5, 2, 0, 1),
                                           (3, 50, 40, 12, 5, 11), (3, 256, 70, 9, 5, 4), (4, 256, 32, 20, 4, 2),
                                           (3, 257, 33, 4, 5, 4), (3, 120, 64, 1, 10, 4), (3, 7, 31, 4, 5, 16)])
def test_lean_kernel_equals_the_default_one(monkeypatch, dtype, b, n, d, k, hw, nb):
    _variant_matches(monkeypatch, "DIFFKFC_CUDA_DCT_LEAN", dtype, b * 13 + n + d, b, n, d, k, hw, nb)
