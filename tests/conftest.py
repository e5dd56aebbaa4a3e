"""Session set-up for the tests. Shared axes live in :mod:`diffkfc.testing`.

Triton kernels run on the CPU through Triton's interpreter when no GPU is present, so
``TRITON_INTERPRET=1`` is set here, before anything imports triton.
"""
import importlib.util
import os
from pathlib import Path

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import diffkfc.ops as ops  # noqa: E402  (after TRITON_INTERPRET)

requires_gpu = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU (run scripts/gpu_check.sh on the device machine)"
)


REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def repo_script():
    """``load(relative_path)``: a script of the repository (``benchmarks/``, ``scripts/``)
    imported as a module, for the tests that run its ``main``."""
    def load(relative: str):
        path = REPO / relative
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def deepmimic_dir(tmp_path_factory):
    """The embedded DeepMimic clips converted once per session; skips without pybullet."""
    pytest.importorskip("pybullet_data", reason="pybullet not installed (pip install 'diffkfc[data]')")
    from diffkfc.data import convert_deepmimic

    return convert_deepmimic(tmp_path_factory.mktemp("dm") / "deepmimic", progress=False)


def pytest_report_header(config):
    return f"diffkfc backends: {ops.available_backends()}; status: {ops.extension_status()}"


@pytest.fixture(autouse=True)
def _one_thread(request):
    """Tiny models run fastest on one intra-op thread (far faster on a busy 2-core CI host).

    The operator tests keep the default thread count, so the kernels' ``at::parallel_for``
    splits are exercised.
    """
    if "ops" in request.node.path.parts:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
