"""A training step reads nothing back to the host (issue 16: no host sync per step).

The step of ``diffkfc train`` (:class:`~diffkfc.training.loop.TrainStep`: keyframe draws,
the full loss with its kinematic terms, backward, clipping, fused Adam as ``train`` builds
it on CUDA, EMA) runs under
:func:`diffkfc.testing.no_host_reads` on the CPU; on a GPU under
``torch.cuda.set_sync_debug_mode("error")``, which also sees the syncs of C++ code.
"""
from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from diffkfc.data import MotionBatch, get_skeleton
from diffkfc.diffusion import NoiseSchedule
from diffkfc.model import DiffKFC, model_config
from diffkfc.testing import HAS_CUDA, no_host_reads
from diffkfc.training.data import step_generator, step_seed
from diffkfc.training.ema import EMA
from diffkfc.training.loop import TrainStep
from diffkfc.training.losses import LossWeights


def _step_and_batches(device: str, *, placement: bool):
    sk = get_skeleton("deepmimic")
    cfg = model_config("tiny", feature_dim=sk.feature_size, text_encoder="hash", placement=placement)
    torch.manual_seed(0)
    net = DiffKFC(cfg).to(device)
    dev = torch.device(device)
    step = TrainStep(
        model=net, net=net, optimizer=torch.optim.Adam(net.parameters(), lr=1e-4, fused=True),  # as on CUDA
        ema=EMA(net, decay=0.999), schedule=NoiseSchedule(num_steps=100).to(device), device=dev,
        amp_dtype=torch.bfloat16 if device == "cuda" else None, grad_clip=1.0,
        loss_kwargs=dict(skeleton=sk, mean=torch.zeros(sk.feature_size, device=device),
                         std=torch.ones(sk.feature_size, device=device), weights=LossWeights()))
    g = torch.Generator().manual_seed(1)
    batches = []
    for _ in range(3):
        lengths = torch.randint(8, 25, (3,), generator=g)
        mask = torch.arange(24)[None] < lengths[:, None]
        feats = torch.randn(3, 24, sk.feature_size, generator=g) * 0.1 * mask[..., None]
        b = MotionBatch(feats, lengths, mask, ["a"] * 3, [""] * 3)
        batches.append((b.to(dev), torch.randn(3, cfg.text_dim, generator=g).to(dev)))
    return step, net, batches


@pytest.mark.parametrize("placement", [False, True], ids=["pose", "placed"])
def test_training_step_reads_nothing_back(placement):
    step, net, batches = _step_and_batches("cpu", placement=placement)
    before = [p.detach().clone() for p in net.parameters()]
    for i, (b, emb) in enumerate(batches):
        gen = step_generator(step_seed(0, i, 0, 1), torch.device("cpu"))
        # the first step fills the caches (device index tables, the optimizer's state)
        with no_host_reads("a training step") if i else contextlib.nullcontext():
            terms = step(b, emb, gen)
    assert np.isfinite(float(terms["loss"]))
    assert set(terms) >= {"loss", "simple", "grad_norm"}
    assert any(not torch.equal(a, p) for a, p in zip(before, net.parameters())), "the weights did not move"


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_training_step_cuda_does_not_sync():
    step, _, batches = _step_and_batches("cuda", placement=True)
    gens = [step_generator(step_seed(0, i, 0, 1), torch.device("cuda")) for i in range(len(batches))]
    step(*batches[0], gens[0])  # the first step builds the optimizer state and the kernels' caches
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for (b, emb), gen in zip(batches[1:], gens[1:]):
            terms = step(b, emb, gen)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert torch.isfinite(terms["loss"]).item()


_X = torch.arange(6.0).view(2, 3)
_SYNCING = {
    "item": lambda: _X[0, 0].item(),
    "bool": lambda: bool(_X.sum() > 0),
    "list index": lambda: _X[:, [0, 2]],
    "array index": lambda: _X[np.array([0, 1])],
    "mask index": lambda: _X[_X > 2],
    "mask write": lambda: _X.clone().__setitem__(_X > 2, torch.zeros(())),
    "nonzero": lambda: torch.nonzero(_X),
    "host tensor": lambda: torch.tensor([1.0]),
    "host write": lambda: _X.clone().__setitem__(0, 1.0),
}


@pytest.mark.parametrize("name", list(_SYNCING))
def test_detector_refuses_each_kind_of_host_read(name):
    with no_host_reads("the block"), pytest.raises(AssertionError, match="inside the block"):
        _SYNCING[name]()


def test_detector_lets_device_work_through():
    idx = torch.tensor([0, 2])
    with no_host_reads("the block"):
        out = _X[0] + _X[:, 1:].sum(-1).mean() + _X.index_select(1, idx).sum() + _X[:, idx].sum()
        y = torch.where(_X > 2, out, _X)  # a mask through where(): no read
    assert float(out.sum()) > 0 and y.shape == _X.shape
