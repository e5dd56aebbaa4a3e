"""Model tests run the ops on the pure-PyTorch reference (the Triton interpreter that the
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
