"""Session set-up for the tests. Shared axes live in :mod:`diffkfc.testing`.

Triton kernels run on the CPU through Triton's interpreter when no GPU is present, so
``TRITON_INTERPRET=1`` is set here, before anything imports triton.
"""
import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import diffkfc.ops as ops  # noqa: E402  (after TRITON_INTERPRET)

requires_gpu = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU (run scripts/gpu_check.sh on the device machine)"
)


def pytest_report_header(config):
    return f"diffkfc backends: {ops.available_backends()}; status: {ops.extension_status()}"
