"""The training data order (diffkfc/training/data.py): every sample once per epoch, the same
batches on any resume, and length-grouped batches (``group_by_length``)."""
from __future__ import annotations

import numpy as np
import pytest

from diffkfc.training.data import ShardedBatches


def _lengths(n, seed=0):
    return np.random.default_rng(seed).integers(40, 197, n)


def _epoch(batches, epoch):
    return np.array([batches._perm(epoch)[i] for i in range(batches.n)])


@pytest.mark.parametrize("n,batch,world,group", [(1000, 16, 1, 5), (203, 8, 2, 3), (7, 4, 1, 2), (100, 3, 1, 1)])
def test_grouped_epoch_is_a_permutation_sorted_in_runs(n, batch, world, group):
    lengths = _lengths(n)
    sb = ShardedBatches(n, batch_size=batch, world_size=world, seed=3, lengths=lengths, group=group)
    run = group * batch * world
    for epoch in range(3):
        order = _epoch(sb, epoch)
        assert sorted(order.tolist()) == list(range(n))
        for k, a in enumerate(range(0, n, run)):
            ln = lengths[order[a:a + run]]
            want = np.sort(ln)[::-1] if k % 2 == 0 else np.sort(ln)
            assert np.array_equal(ln, want), (epoch, k)
    # the same samples per run as the ungrouped order: only their order within a run changes
    plain = ShardedBatches(n, batch_size=batch, world_size=world, seed=3)
    for a in range(0, n, run):
        assert sorted(_epoch(sb, 1)[a:a + run]) == sorted(_epoch(plain, 1)[a:a + run])


def test_grouped_batches_are_padded_less_and_resume_exactly():
    n, batch = 4096, 64
    lengths = _lengths(n, 1)
    plain = ShardedBatches(n, batch_size=batch, seed=0)
    grouped = ShardedBatches(n, batch_size=batch, seed=0, lengths=lengths, group=50)
    steps = range(0, 3 * n // batch)  # three epochs

    def padded(sb):
        return np.mean([lengths[sb.indices(s)].max() for s in steps])

    assert padded(plain) > 190
    assert padded(grouped) < 0.8 * padded(plain)  # mean length 119: padded 121 against 194
    # a fresh sampler (a resumed run) gives every step the same batch, in any order of asking
    again = ShardedBatches(n, batch_size=batch, seed=0, lengths=lengths, group=50)
    for s in (150, 3, 77, 0, 191):
        assert again.indices(s) == grouped.indices(s)
    assert grouped.state_dict(5)["group"] == 50


def test_ranks_share_a_grouped_global_batch():
    n, batch, world = 512, 8, 4
    lengths = _lengths(n, 2)
    ranks = [ShardedBatches(n, batch_size=batch, world_size=world, rank=r, seed=1, lengths=lengths, group=4)
             for r in range(world)]
    for step in range(0, 40):
        seen = [i for sb in ranks for i in sb.indices(step)]
        assert len(set(seen)) == batch * world
        ln = lengths[seen]
        assert ln.max() - ln.min() < 60  # one length band across the ranks (uniform 40..196 at random: ~150)


def test_grouping_arguments_are_checked():
    with pytest.raises(ValueError, match="group > 0 needs the samples' lengths"):
        ShardedBatches(10, batch_size=2, group=3)
    with pytest.raises(ValueError, match="lengths has 9 entries for 10 samples"):
        ShardedBatches(10, batch_size=2, group=3, lengths=np.ones(9))
    with pytest.raises(ValueError, match="group must be an int >= 0"):
        ShardedBatches(10, batch_size=2, group=-1, lengths=np.ones(10))


def test_nominal_lengths_are_the_official_crops(tiny_data):
    from diffkfc.data import MotionDataset

    ds = MotionDataset(tiny_data, "train")
    nominal = ds.nominal_lengths()
    assert nominal.shape == (len(ds),)
    for i in range(len(ds)):
        for _ in range(4):  # HumanML3D's crops: the whole length in units, or one unit less
            assert ds[i]["length"] in (nominal[i], nominal[i] - ds.unit_length)


def test_training_with_length_groups_refuses_random_length_crops(tiny_data, tmp_path):
    from diffkfc.training import train

    from .conftest import tiny_config

    with pytest.raises(ValueError, match="group_by_length: the data set crops motions to random lengths"):
        train(tiny_config(tiny_data, tmp_path / "run", group_by_length=2, augment="clips", max_steps=1))
