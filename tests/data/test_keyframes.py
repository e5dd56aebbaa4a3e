import torch
import pytest

from diffkfc.data import SKELETONS, body_part_mask, feature_slices, keyframe_count, sample_keyframes


@pytest.mark.parametrize("mode", ["random", "uniform", "ends"])
def test_keyframes_counts_and_bounds(mode):
    lengths = torch.tensor([196, 40, 7, 1, 100])
    g = torch.Generator().manual_seed(0)
    m = sample_keyframes(lengths, rate=0.05, mode=mode, generator=g)
    assert m.dtype == torch.bool and m.shape == (5, 196)
    for b, n in enumerate(lengths.tolist()):
        assert not m[b, n:].any()
        k = max(1, int(0.05 * n + 0.5))
        expect = max(k, min(n, 2)) if mode == "ends" else k
        assert int(m[b].sum()) == expect
    if mode == "ends":
        for b, n in enumerate(lengths.tolist()):
            assert m[b, 0] and m[b, n - 1]


def test_keyframes_uniform_and_reproducible():
    m = sample_keyframes(torch.tensor([101]), rate=0.05, mode="uniform")
    assert torch.nonzero(m[0]).flatten().tolist() == [0, 25, 50, 75, 100]
    a = sample_keyframes(torch.tensor([120, 80]), generator=torch.Generator().manual_seed(4))
    b = sample_keyframes(torch.tensor([120, 80]), generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert sample_keyframes(torch.tensor([10]), n_frames=16).shape == (1, 16)
    assert keyframe_count(196) == 10 and keyframe_count(10) == 1 and keyframe_count(0) == 0
    assert int(sample_keyframes(torch.tensor([50]), rate=0.0, min_count=3).sum()) == 3


def test_keyframe_errors():
    with pytest.raises(ValueError, match="mode"):
        sample_keyframes(torch.tensor([10]), mode="every")
    with pytest.raises(ValueError, match="lengths"):
        sample_keyframes(torch.tensor([10.0]))
    with pytest.raises(ValueError, match="n_frames"):
        sample_keyframes(torch.tensor([10]), n_frames=5)


@pytest.mark.parametrize("name", ["t2m", "kit", "deepmimic"])
def test_body_part_masks_partition(name):
    sk = SKELETONS[name]
    lo, up = body_part_mask(sk, "lower"), body_part_mask(sk, "upper")
    assert lo.shape == (sk.feature_size,) and lo.dtype == torch.bool
    assert not (lo & up).any() and (lo | up).all()
    s = feature_slices(sk)
    assert lo[s["root"]].all() and lo[s["contacts"]].all()
    if name == "t2m":  # MDM's lower body: pelvis, hips, knees, ankles, feet
        assert sk.lower_body == (0, 1, 2, 4, 5, 7, 8, 10, 11)
        assert int(lo.sum()) == 4 + 8 * 9 + 9 * 3 + 4
    with pytest.raises(ValueError, match="part"):
        body_part_mask(sk, "left")


def test_sample_keyframes_device_distribution():
    """The vectorised on-device sampler: exact counts inside each length, and the same
    (uniform) distribution over frames as the randperm sampler."""
    from diffkfc.data.keyframe_masks import keyframe_count, sample_keyframes, sample_keyframes_device

    lengths = torch.tensor([1, 5, 19, 40, 196, 0])
    g = torch.Generator().manual_seed(0)
    m = sample_keyframes_device(lengths, rate=0.1, generator=g, n_frames=200)
    assert m.shape == (6, 200) and m.dtype == torch.bool
    assert m.sum(-1).tolist() == [keyframe_count(int(n), 0.1) for n in lengths]
    assert not (m & (torch.arange(200)[None] >= lengths[:, None])).any()
    ln = torch.full((4000,), 20)
    dev = sample_keyframes_device(ln, rate=0.1, generator=torch.Generator().manual_seed(1)).float().mean(0)
    ref = sample_keyframes(ln, rate=0.1, generator=torch.Generator().manual_seed(2)).float().mean(0)
    assert torch.allclose(dev, torch.full((20,), 0.1), atol=0.02) and torch.allclose(ref, dev, atol=0.03)
