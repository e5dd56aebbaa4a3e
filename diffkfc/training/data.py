"""Deterministic, resumable data order for training (one process or ``torchrun``).

Every random draw of a training step comes from seeds derived from
``(seed, step, rank, stream)`` (:func:`step_seed`), never from state carried over from
earlier steps. So step ``s`` of a run resumed at step ``k`` sees exactly the batch,
the keyframes and the noise that step ``s`` of an uninterrupted run sees, whatever
the number of data-loader workers.

Data order: the samples form an endless stream of per-epoch permutations
(``randperm(n)`` seeded from ``(seed, epoch)``, the same on every rank). Global step
``s`` takes the stream positions ``[s·G, (s+1)·G)``, ``G = batch_size · world_size``,
and rank ``r`` keeps positions ``r·B .. (r+1)·B - 1`` of that window — a
``DistributedSampler`` whose epochs may end inside a batch, so data sets smaller than
one global batch work too. Each sample is seen once per epoch across all ranks.

Length grouping (``group > 0`` with the samples' ``lengths``): each run of ``group · G``
positions of an epoch's permutation is sorted by length, longest first in even runs and
shortest first in odd ones (so neighbouring runs meet at similar lengths), as Hugging
Face's ``group_by_length``. A batch then holds motions of similar length and is padded
far less (a batch costs about its padded length); which samples an epoch holds, and the
exact resume, are unchanged.
"""
from __future__ import annotations

import random
from typing import Any, Callable, Sequence

import numpy as np
import torch

__all__ = ["step_seed", "step_generator", "seed_globals", "reseed_dataset", "ShardedBatches", "StepBatches", "DATA_STREAM", "MODEL_STREAM"]

DATA_STREAM = 0  # dataset __getitem__ randomness (crops, caption choice)
MODEL_STREAM = 1  # keyframe sampling, noise, dropout


def step_seed(seed: int, step: int, rank: int, stream: int) -> int:
    """A 63-bit seed mixing the run seed, the step, the rank and a stream id."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(step), int(rank), int(stream)])
    lo, hi = state.generate_state(2, dtype=np.uint32)
    return (int(hi) << 31) ^ int(lo)


def step_generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A generator on ``device`` seeded with ``seed`` (noise is drawn where it is used)."""
    return torch.Generator(device=device).manual_seed(seed)


def seed_globals(seed: int) -> None:
    """Seed python ``random``, numpy's global RNG and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


class ShardedBatches:
    """Which dataset indices rank ``rank`` trains on at each step (see module docstring)."""

    def __init__(self, num_samples: int, *, batch_size: int, world_size: int = 1, rank: int = 0, seed: int = 0,
                 lengths: Sequence[int] | None = None, group: int = 0) -> None:
        if num_samples < 1:
            raise ValueError("ShardedBatches: the data set is empty")
        if batch_size < 1:
            raise ValueError(f"ShardedBatches: batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"ShardedBatches: rank {rank} outside world size {world_size}")
        self.n = int(num_samples)
        self.batch_size = int(batch_size)
        self.world_size = int(world_size)
        self.rank = int(rank)
        self.seed = int(seed)
        if isinstance(group, bool) or not isinstance(group, int) or group < 0:
            raise ValueError(f"ShardedBatches: group must be an int >= 0, got {group!r}")
        self.group = int(group)
        self._lengths = None
        if self.group:
            if lengths is None:
                raise ValueError("ShardedBatches: group > 0 needs the samples' lengths")
            self._lengths = np.asarray(lengths, dtype=np.int64).reshape(-1)
            if self._lengths.shape[0] != self.n:
                raise ValueError(f"ShardedBatches: lengths has {self._lengths.shape[0]} entries for {self.n} samples")
        self._perms: dict[int, np.ndarray] = {}

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.world_size

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._perms.get(epoch)
        if perm is None:
            g = torch.Generator().manual_seed(step_seed(self.seed, epoch, 0, 2**16))
            perm = torch.randperm(self.n, generator=g).numpy()
            if self.group:
                perm = self._grouped(perm)
            if len(self._perms) > 4:
                self._perms.pop(min(self._perms))
            self._perms[epoch] = perm
        return perm

    def _grouped(self, perm: np.ndarray) -> np.ndarray:
        """Each run of ``group · global_batch`` positions sorted by length (stably), longest
        first in even runs, shortest first in odd ones."""
        run = self.group * self.global_batch
        out = perm.copy()
        for k, a in enumerate(range(0, self.n, run)):
            chunk = perm[a:a + run]
            key = self._lengths[chunk]
            order = np.argsort(-key if k % 2 == 0 else key, kind="stable")
            out[a:a + run] = chunk[order]
        return out

    def position(self, step: int) -> tuple[int, int]:
        """``(epoch, offset in epoch)`` of the first sample of global step ``step``."""
        return divmod(int(step) * self.global_batch, self.n)

    def indices(self, step: int) -> list[int]:
        start = int(step) * self.global_batch + self.rank * self.batch_size
        out = []
        for p in range(start, start + self.batch_size):
            epoch, off = divmod(p, self.n)
            out.append(int(self._perm(epoch)[off]))
        return out

    def state_dict(self, step: int) -> dict[str, Any]:
        epoch, offset = self.position(step)
        return {"epoch": epoch, "offset": offset, "step": int(step), "num_samples": self.n,
                "batch_size": self.batch_size, "world_size": self.world_size, "seed": self.seed, "group": self.group}


def reseed_dataset(dataset: Any, seed: int) -> None:
    """Point a data set's own random generator (crops, caption choice) at ``seed``.

    Uses ``dataset.reseed(seed)`` when the data set has it; ``MotionDataset`` without it
    keeps a private numpy ``Generator`` (``_rng``, owned per process/worker), which is
    replaced here.
    """
    if hasattr(dataset, "reseed"):
        dataset.reseed(seed)
    elif hasattr(dataset, "_rng") and hasattr(dataset, "_rng_owner"):
        import os

        info = torch.utils.data.get_worker_info()
        dataset._rng = np.random.default_rng(seed)
        dataset._rng_owner = (os.getpid(), None if info is None else info.id)


class StepBatches(torch.utils.data.Dataset):
    """Item ``i`` is ``(step, batch)`` for step ``start + i``: the rank's collated batch.

    Seeds python/numpy/torch from ``(seed, step, rank, DATA_STREAM)`` before reading the
    samples, so any randomness inside the data set is reproducible in the main process
    and in data-loader workers alike. Use with ``DataLoader(batch_size=None)``.
    """

    def __init__(
        self,
        dataset: Sequence[Any],
        batches: ShardedBatches,
        collate: Callable[[list[Any]], Any],
        *,
        start: int,
        stop: int,
    ) -> None:
        self.dataset = dataset
        self.batches = batches
        self.collate = collate
        self.start = int(start)
        self.stop = int(stop)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __getitem__(self, i: int) -> tuple[int, Any]:
        step = self.start + int(i)
        seed = step_seed(self.batches.seed, step, self.batches.rank, DATA_STREAM)
        seed_globals(seed)
        reseed_dataset(self.dataset, seed)
        items = [self.dataset[j] for j in self.batches.indices(step)]
        return step, self.collate(items)
