"""prefetch_to_device: the next batch's copies ahead, on a side stream."""
from __future__ import annotations

import pytest
import torch

from diffkfc.training.prefetch import prefetch_to_device


def test_on_the_cpu_it_moves_each_item_once_in_order():
    calls = []

    def move(i):
        calls.append(i)
        return i * 10

    assert list(prefetch_to_device(range(5), move, "cpu")) == [0, 10, 20, 30, 40]
    assert calls == [0, 1, 2, 3, 4]
    assert list(prefetch_to_device([], move, "cpu")) == []


def test_the_setting_is_checked(monkeypatch):
    monkeypatch.setenv("DIFFKFC_PREFETCH", "yes")
    with pytest.raises(ValueError, match="DIFFKFC_PREFETCH"):
        list(prefetch_to_device(range(2), lambda i: i, "cpu"))
    monkeypatch.setenv("DIFFKFC_PREFETCH", "0")
    assert list(prefetch_to_device(range(2), lambda i: i, "cpu")) == [0, 1]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_on_cuda_it_moves_one_item_ahead_and_the_values_arrive():
    device = torch.device("cuda")
    host = [torch.randn(64, 132, 263).pin_memory() for _ in range(4)]
    order = []

    def move(i):
        order.append(i)
        return i, host[i].to(device, non_blocking=True)

    got = []
    w = torch.randn(4096, 4096, device=device)
    for i, x in prefetch_to_device(range(4), move, device):
        assert order[-1] == min(i + 1, 3)  # the next item's copies are issued before this one is used
        for _ in range(20):  # compute on the default stream while the next copy runs
            w = torch.tanh(w @ w * 1e-3)
        got.append(x.sum().item())
        del x  # freed while the side stream's block is still recorded on this stream
    for i, value in enumerate(got):
        assert value == pytest.approx(float(host[i].sum()), rel=1e-4)
    assert torch.cuda.current_stream(device) == torch.cuda.default_stream(device)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_every_call_copies_on_the_same_side_stream():
    """One copy stream per device for the process (the allocator's blocks are per stream)."""
    from diffkfc.training.prefetch import side_stream

    device = torch.device("cuda")
    seen = []

    def move(i):
        seen.append(torch.cuda.current_stream(device))
        return torch.ones(4).pin_memory().to(device, non_blocking=True)

    for _ in range(2):
        assert [float(x.sum()) for x in prefetch_to_device(range(2), move, device)] == [4.0, 4.0]
    assert len(seen) == 4 and all(s == side_stream(device) for s in seen)
    assert side_stream("cuda") == side_stream(device) != torch.cuda.current_stream(device)
