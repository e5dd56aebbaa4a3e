import pytest
import torch


@pytest.fixture(autouse=True)
def _fast_cpu(monkeypatch):
    """Tiny models: one thread, and no interpreted Triton kernels (the suite's conftest sets
    TRITON_INTERPRET=1, which makes the automatic backend choice pick them on CPU)."""
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
