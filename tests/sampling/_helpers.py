"""Tiny model, checkpoint and counting wrapper shared by the sampling tests."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from diffkfc.model import DiffKFC, HashEncoder, Keyframes, model_config

SKELETON = "deepmimic"
D = 215  # deepmimic feature size


def tiny_model(seed: int = 0, feature_dim: int = D) -> DiffKFC:
    torch.manual_seed(seed)
    return DiffKFC(model_config("tiny", feature_dim=feature_dim)).eval()


def encoder() -> HashEncoder:
    return HashEncoder(dim=64)


class Counting(torch.nn.Module):
    """Wraps a model, counting ``denoise`` and ``encode_condition`` calls (and their batch sizes)."""

    def __init__(self, model):
        super().__init__()
        self.inner = model
        self.config = model.config
        self.denoise_calls: list[int] = []
        self.encode_calls: list[int] = []

    def encode_condition(self, text_emb, keyframes, pad_mask=None):
        self.encode_calls.append(text_emb.shape[0])
        return self.inner.encode_condition(text_emb, keyframes, pad_mask)

    def denoise(self, x_t, t, cond, pad_mask=None):
        self.denoise_calls.append(x_t.shape[0])
        return self.inner.denoise(x_t, t, cond, pad_mask)


def keyframes(b: int, n: int, frames, seed: int = 1, d: int = D) -> Keyframes:
    g = torch.Generator().manual_seed(seed)
    k = max(len(f) for f in frames)
    idx = torch.full((b, k), -1, dtype=torch.long)
    for i, f in enumerate(frames):
        idx[i, : len(f)] = torch.tensor(f)
    return Keyframes.from_indices(idx, torch.randn(b, n, d, generator=g))


def write_checkpoint(path: Path, seed: int = 0) -> Path:
    from diffkfc.model.checkpoint import save_checkpoint

    model = tiny_model(seed)
    rng = np.random.default_rng(0)
    mean = rng.normal(size=D).astype(np.float32) * 0.01
    std = (np.abs(rng.normal(size=D)) * 0.05 + 0.05).astype(np.float32)
    save_checkpoint(path, model, step=0, extra_config={
        "mean": mean.tolist(), "std": std.tolist(), "skeleton": SKELETON, "text_encoder": "hash",
        "feature_dim": D, "model_id": "tiny-test"})
    return path


def smooth_positions(length: int, seed: int) -> np.ndarray:
    """``[length + 1, J, 3]`` smooth random joints on the deepmimic skeleton, walking along +x."""
    from diffkfc.data.skeleton import get_skeleton

    sk = get_skeleton(SKELETON)
    rng = np.random.default_rng(seed)
    offs = np.array(sk.offsets)
    pos = np.zeros((length + 1, sk.num_joints, 3))
    for j, p in enumerate(sk.parents):
        pos[:, j] = (pos[:, p] if p >= 0 else np.array([0, 0.9, 0])) + offs[j]
    t = np.linspace(0, 2 * np.pi, length + 1)[:, None, None]
    pos = pos + 0.05 * np.sin(t + rng.normal(size=(1, sk.num_joints, 3)))
    pos[:, :, 0] += np.linspace(0, 1, length + 1)[:, None]
    return pos


def reference_npz(path: Path, length: int = 60, seed: int = 3) -> Path:
    """A motion file we wrote: :func:`smooth_positions` on the deepmimic skeleton."""
    from diffkfc.data.features import positions_to_features
    from diffkfc.io import save_motion_npz

    pos = smooth_positions(length, seed)
    feats = positions_to_features(pos, SKELETON)
    save_motion_npz(path, features=feats, joints=pos[:-1], text="ref", keyframe_idx=[], settings={}, seed=0,
                    model_id="ref", skeleton=SKELETON, fps=20.0, length=length)
    return path
