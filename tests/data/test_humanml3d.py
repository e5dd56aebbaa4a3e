import json

import numpy as np
import pytest
import torch

from diffkfc.data import MotionDataset, collate_motions, feature_size


def make_dir(root, f=263, mean=None, std=None):
    rng = np.random.default_rng(0)
    (root / "new_joint_vecs").mkdir(parents=True)
    (root / "texts").mkdir()
    lengths = {"000001": 30, "000002": 100, "000003": 250, "000004": 199, "000005": 200, "000006": 120}
    for name, n in lengths.items():
        np.save(root / "new_joint_vecs" / f"{name}.npy", rng.normal(size=(n, f)).astype(np.float32))
    texts = {
        "000001": ["too short#too/ADJ short/ADJ#0.0#0.0"],
        "000002": ["a person walks#a/DET person/NOUN walk/VERB#0.0#0.0",
                   "someone walks forward#someone/PRON walk/VERB forward/ADV#0.0#0.0"],
        # whole motion too long, but its tagged part (1.0 s .. 5.0 s = frames 20..100) is kept
        "000003": ["a person jumps#a/DET person/NOUN jump/VERB#0.0#0.0",
                   "a person waves#a/DET person/NOUN wave/VERB#1.0#5.0",
                   "a tiny cut#a/DET tiny/ADJ cut/NOUN#1.0#2.0"],
        "000004": ["longest kept#longest/ADJ kept/VERB#0.0#0.0"],
        "000005": ["too long#too/ADV long/ADJ#nan#nan"],
        "000006": ["a test motion#a/DET test/NOUN motion/NOUN#0.0#0.0"],
    }
    for name, lines in texts.items():
        (root / "texts" / f"{name}.txt").write_text("\n".join(lines) + "\n")
    (root / "train.txt").write_text("000001\n000002\n000003\n000004\n000005\n")
    (root / "val.txt").write_text("000006\n")
    (root / "test.txt").write_text("000006\n")
    np.save(root / "Mean.npy", (mean if mean is not None else np.full(f, 0.5)).astype(np.float32))
    np.save(root / "Std.npy", (std if std is not None else np.full(f, 2.0)).astype(np.float32))
    return root


def test_dataset_rules(tmp_path):
    root = make_dir(tmp_path / "hml")
    ds = MotionDataset(root, "train", seed=0)
    assert ds.skeleton.name == "t2m" and ds.feature_dim == 263
    assert sorted(ds.names) == ["000002", "000003@20-100", "000004"]
    assert ds.texts_of("000003@20-100") == ["a person waves"]
    assert set(ds.all_captions()) == {"a person walks", "someone walks forward", "a person waves", "longest kept"}
    raw = np.load(root / "new_joint_vecs" / "000003.npy")[20:100]
    assert np.array_equal(ds.motion("000003@20-100"), raw)
    for _ in range(20):
        for i in range(len(ds)):
            it = ds[i]
            n = it["length"]
            assert n % 4 == 0 and n <= 196 and it["features"].shape == (n, 263)
            assert it["features"].dtype == torch.float32
            assert it["text"] in ds.texts_of(it["name"])
    # normalisation: the item is a crop of (motion - mean) / std
    it = ds[ds.names.index("000004")]
    full = (np.load(root / "new_joint_vecs" / "000004.npy") - 0.5) / 2.0
    x = it["features"].numpy()
    starts = [s for s in range(len(full) - len(x) + 1) if np.allclose(full[s:s + len(x)], x, atol=1e-6)]
    assert starts
    raw_ds = MotionDataset(root, "train", normalize=False, random_crop=False)
    it = raw_ds[raw_ds.names.index("000002")]
    assert it["length"] == 100 and np.allclose(it["features"].numpy(), np.load(root / "new_joint_vecs" / "000002.npy"))
    assert np.allclose(ds.denormalize_features(ds.normalize_features(raw[:3])), raw[:3], atol=1e-5)
    assert len(MotionDataset(root, "test")) == 1
    # different min/max limits
    assert "000001" in MotionDataset(root, "train", min_length=24).names


def test_collate(tmp_path):
    ds = MotionDataset(make_dir(tmp_path / "hml"), "train", seed=1)
    batch = collate_motions([ds[i] for i in range(len(ds))])
    assert batch.features.shape[0] == 3 and batch.features.shape[2] == 263
    assert batch.lengths.dtype == torch.int64
    assert torch.equal(batch.mask.sum(1), batch.lengths)
    for b in range(3):
        assert (batch.features[b, batch.lengths[b]:] == 0).all()
    assert len(batch.texts) == len(batch.names) == 3
    moved = batch.to("cpu")
    assert torch.equal(moved.features, batch.features)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_motions)
    assert sum(len(b) for b in loader) == 3
    # length buckets: a multiple of pad_multiple, never past max_frames nor below the longest
    items = [ds[i] for i in range(len(ds))]  # (each access may crop anew)
    batch = collate_motions(items)
    longest = int(batch.lengths.max())
    bucketed = collate_motions(items, pad_multiple=32)
    assert bucketed.features.shape[1] == -(-longest // 32) * 32
    assert torch.equal(bucketed.features[:, :longest], batch.features) and (bucketed.features[:, longest:] == 0).all()
    assert torch.equal(bucketed.mask.sum(1), batch.lengths)
    capped = collate_motions(items, pad_multiple=1000, max_frames=longest + 1)
    assert capped.features.shape[1] == longest + 1
    assert collate_motions(items, pad_multiple=1000, max_frames=longest - 1).features.shape[1] == longest
    # pad_offset: frames + offset (the decoder's condition tokens) land on the multiple
    for offset in (2, 34):
        shifted = collate_motions(items, pad_multiple=32, pad_offset=offset).features.shape[1]
        assert shifted >= longest and (shifted + offset) % 32 == 0 and shifted - 32 < longest
    with pytest.raises(ValueError, match="pad_offset"):
        collate_motions(items, pad_multiple=32, pad_offset=-1)
    from diffkfc.data import bucket_length

    assert [bucket_length(n, 32, 2) for n in (1, 30, 31, 126, 127)] == [30, 30, 62, 126, 158]
    assert bucket_length(191, 32, 2, max_frames=196) == 196 and bucket_length(197, 32, 2, max_frames=196) == 197
    with pytest.raises(ValueError, match="multiple"):
        bucket_length(10, 0)
    pinned = batch.pin_memory() if torch.cuda.is_available() else None  # pinning needs a CUDA runtime
    if pinned is not None:
        assert pinned.features.is_pinned() and torch.equal(pinned.features, batch.features)


def test_dataset_with_real_stats(tmp_path, sample_dir):
    root = tmp_path / "real"
    make_dir(root, mean=np.load(sample_dir / "Mean.npy"), std=np.load(sample_dir / "Std.npy"))
    motion = np.load(sample_dir / "new_joint_vecs_012314.npy")
    np.save(root / "new_joint_vecs" / "012314.npy", motion)
    (root / "texts" / "012314.txt").write_text("a person turns around#a/DET person/NOUN turn/VERB#0.0#0.0\n")
    (root / "test.txt").write_text("012314\n")
    ds = MotionDataset(root, "test", random_crop=False)
    x = ds[0]["features"].numpy()
    assert x.shape == (168, 263)
    assert np.allclose(x * ds.std + ds.mean, motion[:168], atol=1e-5)
    assert np.abs(x).max() < 50


def test_dataset_errors(tmp_path):
    root = make_dir(tmp_path / "a")
    (root / "Mean.npy").unlink()
    with pytest.raises(FileNotFoundError, match="Mean.npy"):
        MotionDataset(root)

    root = make_dir(tmp_path / "b")
    np.save(root / "new_joint_vecs" / "000002.npy", np.zeros((100, 251), np.float32))
    with pytest.raises(ValueError, match=r"000002\.npy.*263"):
        MotionDataset(root)

    root = make_dir(tmp_path / "c")
    (root / "texts" / "000004.txt").write_text("ok#ok/ADJ#0.0#0.0\na caption without fields\n")
    with pytest.raises(ValueError, match=r"000004\.txt:2"):
        MotionDataset(root)

    root = make_dir(tmp_path / "d", f=100)
    with pytest.raises(ValueError, match="feature size 100"):
        MotionDataset(root)
    (root / "meta.json").write_text(json.dumps({"skeleton": "kit"}))
    with pytest.raises(ValueError, match="Mean.npy.*kit"):
        MotionDataset(root)

    root = make_dir(tmp_path / "e")
    (root / "train.txt").write_text("000002\n999999\n")
    with pytest.raises(FileNotFoundError, match="999999"):
        MotionDataset(root)
    with pytest.raises(FileNotFoundError, match="nosuch.txt"):
        MotionDataset(root, "nosuch")


def test_kit_inferred(tmp_path):
    root = make_dir(tmp_path / "kit", f=feature_size("kit"))
    ds = MotionDataset(root, "train")
    assert ds.skeleton.name == "kit" and ds.min_length == 24 and ds.fps == 12.5
