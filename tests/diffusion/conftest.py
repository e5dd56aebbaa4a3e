"""Model and diffusion tests run the ops on the pure-PyTorch reference (the Triton interpreter that the
session conftest enables on CPU is far too slow for whole-model tests); one test compares
the model on every compiled backend present against it."""
import os

import pytest

import diffkfc.ops as ops


@pytest.fixture
def any_backend():
    """Request this fixture to run a test on the automatic backend choice (no forcing)."""


@pytest.fixture(autouse=True)
def _reference_backend(request):
    if "any_backend" in request.fixturenames or os.environ.get("DIFFKFC_BACKEND"):
        yield
        return
    with ops.backend("reference"):
        yield


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models run fastest on one thread (and far faster on a loaded machine)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
