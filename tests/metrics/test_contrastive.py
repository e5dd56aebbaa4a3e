"""The contrastive text–motion evaluator: training, save / load, the shipped weights."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from diffkfc.metrics.contrastive import (ContrastiveConfig, ContrastiveEvaluator, contrastive_loss,
                                         load_contrastive_evaluator, train_contrastive_evaluator)
from diffkfc.metrics.evaluator import builtin_evaluator, evaluator_metrics, load_evaluator


def _pairs(data, n=128, seed=3, deepmimic_only=False):
    """``n`` random crops of the 'all' split; ``deepmimic_only``: of the DeepMimic clips alone
    (without the extra clips the embedded data has had since the shipped evaluator was trained)."""
    from diffkfc.data import MotionDataset, collate_motions

    ds = MotionDataset(data, "all", normalize=False, random_crop=True, seed=seed)
    idx = list(range(len(ds)))
    if deepmimic_only:
        extra = set(json.loads((data / "meta.json").read_text()).get("extra", {}).get("clips", {}))
        idx = [i for i in idx if ds.names[i] not in extra]
    return collate_motions([ds[idx[i % len(idx)]] for i in range(n)])


def _rp1(ev, mb, shuffle=False):
    t, m = ev.encode_text(mb.texts), ev.encode_motion(mb.features, mb.lengths)
    if shuffle:
        m = m[torch.randperm(m.shape[0], generator=torch.Generator().manual_seed(0))]
    # a seeded batch split: R-Precision shuffles rows into batches of 32
    return evaluator_metrics(t, m, m, batch=32, generator=0)["rp1"]


def test_loss_prefers_matched_pairs():
    g = torch.Generator().manual_seed(0)
    t = torch.nn.functional.normalize(torch.randn(6, 8, generator=g), dim=-1)
    classes = list("abcdef")
    assert contrastive_loss(t, t, classes) < contrastive_loss(t, t.flip(0), classes)
    # a repeated class: both copies are positives, so matching either costs the same
    same = contrastive_loss(t[[0, 0, 1]], t[[0, 0, 1]], ["a", "a", "b"])
    assert torch.isfinite(same)


def test_training_learns_pairs_and_round_trips(deepmimic_dir, tmp_path):
    out = tmp_path / "ev"
    ev = train_contrastive_evaluator(deepmimic_dir, out, steps=200, hidden=64, embed_dim=32, progress=False,
                                     log_every=0)
    mb = _pairs(deepmimic_dir)
    rp, rp_shuffled = _rp1(ev, mb), _rp1(ev, mb, shuffle=True)
    assert rp > rp_shuffled + 0.25, (rp, rp_shuffled)
    back = load_evaluator(out)
    torch.testing.assert_close(back.encode_motion(mb.features, mb.lengths), ev.encode_motion(mb.features, mb.lengths))
    torch.testing.assert_close(back.encode_text(mb.texts), ev.encode_text(mb.texts))
    meta = json.loads((out / "config.json").read_text())
    assert meta["config"]["skeleton"] == "deepmimic" and meta["train"]["steps"] == 200


def test_shipped_evaluator_scores_the_embedded_data(deepmimic_dir):
    ev = builtin_evaluator("deepmimic", 215)
    assert isinstance(ev, ContrastiveEvaluator)
    assert builtin_evaluator("t2m", 263) is None
    # the clips it was trained on (the DeepMimic ones; the extra clips joined the data later)
    mb = _pairs(deepmimic_dir, deepmimic_only=True)
    rp, rp_shuffled = _rp1(ev, mb), _rp1(ev, mb, shuffle=True)
    # chance is 1/32; 12 crop seeds give 0.41-0.49 with the shipped weights
    assert rp > 0.35 and rp > rp_shuffled + 0.3, (rp, rp_shuffled)
    emb = ev.encode_motion(mb.features, mb.lengths)
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(emb.shape[0]))


def test_errors_name_the_argument(tmp_path):
    cfg = ContrastiveConfig(feature_dim=6, hidden=8, embed_dim=4)
    ev = ContrastiveEvaluator(cfg, np.zeros(6), np.ones(6))
    with pytest.raises(ValueError, match="features must be"):
        ev.encode_motion(torch.zeros(2, 8, 5), torch.tensor([8, 8]))
    with pytest.raises(ValueError, match="lengths must be"):
        ev.encode_motion(torch.zeros(2, 8, 6), torch.tensor([9, 8]))
    with pytest.raises(TypeError, match="texts"):
        ev.encode_text("a person walks")
    with pytest.raises(ValueError, match="hidden must be even"):
        ContrastiveConfig(feature_dim=6, hidden=7)
    out = ev.save(tmp_path / "ev")
    assert load_contrastive_evaluator(out).config == cfg
    (out / "weights.safetensors").unlink()
    with pytest.raises(ValueError, match="weights.safetensors not found"):
        load_evaluator(out)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text('{"format": "something"}')
    (tmp_path / "bad" / "weights.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="format"):
        load_evaluator(tmp_path / "bad")
    (tmp_path / "t2m" / "text_mot_match" / "model").mkdir(parents=True)
    (tmp_path / "t2m" / "text_mot_match" / "model" / "finest.tar").write_bytes(b"")
    with pytest.raises(ValueError, match="official T2M evaluator"):
        load_evaluator(tmp_path / "t2m")
    with pytest.raises(ValueError, match="not found"):
        load_evaluator(tmp_path / "missing")
