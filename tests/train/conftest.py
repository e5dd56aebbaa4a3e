"""Fixtures for the training tests: a tiny synthetic HumanML3D-format data set."""
from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from diffkfc.testing import run_process_group

REPO = Path(__file__).resolve().parents[2]


def make_dataset(root, *, skeleton: str = "deepmimic", n_motions: int = 6, seed: int = 0):
    """Smooth synthetic motions on ``skeleton`` (rest pose + per-joint sinusoids + walking root)."""
    from diffkfc.data.features import positions_to_features
    from diffkfc.data.humanml3d import write_motion_dir
    from diffkfc.data.skeleton import get_skeleton

    sk = get_skeleton(skeleton)
    rng = np.random.default_rng(seed)
    rest = np.zeros((sk.num_joints, 3))
    for j, p in enumerate(sk.parents):
        if p >= 0:
            rest[j] = rest[p] + np.asarray(sk.offsets[j])
    rest[:, 1] -= rest[:, 1].min()
    verbs = ["walks", "runs", "jumps", "waves", "kicks", "spins"]
    motions, captions = {}, {}
    for i in range(n_motions):
        t = np.arange(int(rng.integers(48, 72)) + 1) / 20.0
        freq = rng.uniform(0.5, 2.0, size=(sk.num_joints, 3))
        amp = rng.uniform(0.0, 0.08, size=(sk.num_joints, 3))
        pos = rest[None] + amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None])
        pos[..., 2] += (0.5 + i * 0.2) * t[:, None]
        name = f"m{i:03d}"
        motions[name] = positions_to_features(pos, sk)
        captions[name] = [f"a person {verbs[i % len(verbs)]} forward", f"someone {verbs[i % len(verbs)]} slowly"]
    names = sorted(motions)
    return write_motion_dir(root, motions, captions, {"train": names, "val": names[:2], "test": names[:2]}, sk)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "synth")


def tiny_config(data, out, **kw):
    from diffkfc.training import TrainConfig

    base = dict(data=str(data), out=None if out is None else str(out), preset="tiny", text_encoder="hash", batch_size=4, max_steps=10,
                save_every=10, log_every=5, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_python(args, *, timeout=120, env=None):
    full = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                OMP_NUM_THREADS="1", **(env or {}))
    return run_process_group([sys.executable, *args], cwd=REPO, env=full, timeout=timeout)
