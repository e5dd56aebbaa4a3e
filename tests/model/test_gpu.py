"""GPU checks of the model and the loss: bf16 autocast on CUDA with every backend present.

Skipped without a GPU. On the GPU machine (where pytest may be missing) run it as a
script: ``python tests/model/test_gpu.py``.
"""
from __future__ import annotations

import time

import pytest
import torch

requires_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def _setup(preset: str = "paper", b: int = 8, n: int = 196, **overrides):
    from diffkfc.model import DiffKFC, Keyframes, model_config

    torch.manual_seed(0)
    model = DiffKFC(model_config(preset, **overrides)).cuda()
    d, e = model.config.feature_dim, model.config.text_dim
    lengths = torch.randint(40, n + 1, (b,), device="cuda")
    lengths[0] = n
    pad = torch.arange(n, device="cuda")[None] < lengths[:, None]
    x = torch.randn(b, n, d, device="cuda")
    kf = Keyframes(torch.rand(b, n, device="cuda") < 0.05, torch.randn(b, n, d, device="cuda"))
    return model, x, torch.randint(0, 1000, (b,), device="cuda"), torch.randn(b, e, device="cuda"), kf, pad


@requires_gpu
def test_bf16_autocast_all_backends_cuda():
    """bf16 autocast forward + backward of the paper model on every backend. Against the
    float32 reference forward, each backend's error is at most 2x the error of the
    reference backend under the same autocast (STYLE item 7). Dropout is off (eval), so
    every run computes the same function."""
    import diffkfc.ops as ops

    model, x, t, text, kf, pad = _setup()
    model.eval()
    with torch.no_grad(), ops.backend("reference"):
        truth = model(x, t, text, kf, pad).double()
    errs = {}
    for name in ["reference"] + [bk for bk in ("triton", "cuda") if ops.can_run(bk, torch.device("cuda"))[0]]:
        with ops.backend(name), torch.autocast("cuda", dtype=torch.bfloat16):
            model.zero_grad()
            out = model(x, t, text, kf, pad)
            out.float().square().mean().backward()
        assert out.dtype == torch.bfloat16 and torch.isfinite(out.float()).all(), name
        grads = [p.grad for p in model.parameters() if p.requires_grad]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), name
        errs[name] = ((out.double() - truth).norm() / truth.norm()).item()
        print(f"{name}: bf16 relative error against the fp32 reference {errs[name]:.3e}")
    for name, err in errs.items():
        assert err <= 2 * errs["reference"] + 1e-3, (name, errs)


@requires_gpu
def test_training_step_cuda():
    from types import SimpleNamespace

    from diffkfc.diffusion import NoiseSchedule
    from diffkfc.training.losses import LossWeights, training_loss
    from diffkfc.model import Keyframes

    model, x, _, text, _, pad = _setup(b=64)
    batch = SimpleNamespace(features=x * pad[..., None], lengths=pad.sum(-1), mask=pad, texts=[""] * 64)
    sched = NoiseSchedule().cuda()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    kf = Keyframes(torch.rand(x.shape[:2], device="cuda") < 0.05, x)

    def step():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss, _ = training_loss(model, batch, text, sched, weights=LossWeights.simple_only(), keyframes=kf)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(10):
        loss = step()
    torch.cuda.synchronize()
    print(f"paper preset, B=64 N=196 bf16 train step: {(time.perf_counter() - start) / 10 * 1e3:.1f} ms "
          f"on {torch.cuda.get_device_name()}; loss {float(loss):.3f}")
    assert torch.isfinite(loss)


if __name__ == "__main__":
    test_bf16_autocast_all_backends_cuda()
    test_training_step_cuda()
