import pytest
import torch

from diffkfc.model import Keyframes


def test_from_indices_and_views():
    values = torch.randn(2, 6, 4)
    kf = Keyframes.from_indices(torch.tensor([[0, 3], [5, -1]]), values)
    assert kf.mask.tolist() == [[True, False, False, True, False, False], [False] * 5 + [True]]
    assert kf.feature_mask().shape == (2, 6, 4) and kf.frame_mask().equal(kf.mask)
    assert kf.indices().tolist() == [[0, 3], [5, -1]]
    assert kf.count().tolist() == [2, 1]
    mv = kf.masked_values()
    assert torch.equal(mv[0, 0], values[0, 0]) and (mv[0, 1] == 0).all()


def test_per_feature_frame_mask_and_drop():
    mask = torch.zeros(2, 5, 3, dtype=torch.bool)
    mask[0, 2, 1] = True
    mask[1, :, 0] = True
    kf = Keyframes(mask, torch.randn(2, 5, 3))
    assert kf.per_feature
    assert kf.frame_mask().tolist() == [[False, False, True, False, False], [True] * 5]
    dropped = kf.drop(torch.tensor([True, False]))
    assert not dropped.mask[0].any() and dropped.mask[1].equal(mask[1])
    both = Keyframes.cat(kf, Keyframes.empty(1, 5, 3))
    assert both.mask.shape == (3, 5, 3) and not both.mask[2].any()


def test_validation():
    with pytest.raises(TypeError, match="bool"):
        Keyframes(torch.zeros(1, 4), torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="mask"):
        Keyframes(torch.zeros(1, 3, dtype=torch.bool), torch.zeros(1, 4, 2))
    vals = torch.zeros(1, 4, 2)
    vals[0, 1, 0] = float("nan")
    Keyframes(torch.tensor([[True, False, False, False]]), vals)  # NaN where not given: fine
    with pytest.raises(ValueError, match="NaN"):
        Keyframes(torch.tensor([[False, True, False, False]]), vals)
    with pytest.raises(ValueError, match="key_idx"):
        Keyframes.from_indices(torch.tensor([[4]]), torch.zeros(1, 4, 2))
