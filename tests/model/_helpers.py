"""Tiny synthetic inputs for the model tests (built here, independent of diffkfc.data)."""
from __future__ import annotations

import torch

from diffkfc.model import DiffKFC, Keyframes, model_config

D = 12


def tiny_model(seed: int = 0, **overrides) -> DiffKFC:
    torch.manual_seed(seed)
    overrides.setdefault("feature_dim", D)
    return DiffKFC(model_config("tiny", **overrides)).eval()


def inputs(model: DiffKFC, b: int = 3, n: int = 20, lengths=None, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    d, e = model.config.feature_dim, model.config.text_dim
    lengths = torch.tensor(lengths if lengths is not None else [n] * b)
    pad = torch.arange(n)[None] < lengths[:, None]
    x_t = torch.randn(b, n, d, generator=g)
    text = torch.randn(b, e, generator=g)
    values = torch.randn(b, n, d, generator=g)
    key_idx = torch.stack([torch.tensor([0, int(length) // 2, int(length) - 1]) for length in lengths])
    kf = Keyframes.from_indices(key_idx, values)
    t = torch.randint(0, 1000, (b,), generator=g)
    return x_t, t, text, kf, pad
