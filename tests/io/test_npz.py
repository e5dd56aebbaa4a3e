"""Motion .npz round trip, atomic writes and error messages."""
from __future__ import annotations

import numpy as np
import pytest

from diffkfc.io import MotionFileError, atomic_write, load_motion_npz, save_motion_npz


def _kwargs(t=30, j=5, **over):
    rng = np.random.default_rng(0)
    kw = dict(features=rng.normal(size=(t, 12)), joints=rng.normal(size=(t, j, 3)), text="a person waves",
              keyframe_idx=np.array([0, 7, t - 1]), settings={"guidance": 2.5, "steps": np.int64(50), "r": [1, 2]},
              seed=123, model_id="tiny-v1", skeleton="t2m", fps=20, length=t, extra={"foot_contact": np.ones((t, 4))})
    kw.update(over)
    return kw


def test_round_trip(tmp_path):
    kw = _kwargs()
    path = save_motion_npz(tmp_path / "m.npz", **kw)
    rec = load_motion_npz(path)
    np.testing.assert_allclose(rec.features, kw["features"], atol=1e-6)
    np.testing.assert_allclose(rec.joints, kw["joints"], atol=1e-6)
    assert rec.joints.dtype == np.float32 and rec.keyframe_idx.dtype == np.int64
    assert rec.keyframe_idx.tolist() == [0, 7, 29]
    assert rec.settings == {"guidance": 2.5, "steps": 50, "r": [1, 2]}
    assert (rec.text, rec.seed, rec.model_id, rec.skeleton, rec.fps, rec.length) == (
        "a person waves", 123, "tiny-v1", "t2m", 20.0, 30)
    np.testing.assert_array_equal(rec.extra["foot_contact"], np.ones((30, 4)))
    assert not rec.joints.flags.writeable
    with np.load(path, allow_pickle=False) as z:  # plain arrays only, no pickles
        assert all(z[k].dtype != object for k in z.files)


def test_written_uncompressed_and_compressed_files_still_read(tmp_path):
    """Members are stored, not deflated (zlib cost ~50x the write time for ~10 % of the
    bytes); a file with the same members compressed, as older versions wrote, reads the same."""
    import zipfile

    path = save_motion_npz(tmp_path / "m.npz", **_kwargs())
    with zipfile.ZipFile(path) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
        members = {i.filename: z.read(i.filename) for i in z.infolist()}
    old = tmp_path / "old.npz"
    with zipfile.ZipFile(old, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    a, b = load_motion_npz(path), load_motion_npz(old)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert (a.text, a.settings, a.seed, a.length) == (b.text, b.settings, b.seed, b.length)


def test_features_none_and_t_minus_one(tmp_path):
    rec = load_motion_npz(save_motion_npz(tmp_path / "a.npz", **_kwargs(features=None)))
    assert rec.features.shape == (30, 0)
    rec = load_motion_npz(save_motion_npz(tmp_path / "b.npz", **_kwargs(features=np.zeros((29, 4)))))
    assert rec.features.shape == (29, 4)


def test_failing_writer_keeps_existing_file(tmp_path):
    target = tmp_path / "out.npz"
    save_motion_npz(target, **_kwargs())
    before = target.read_bytes()

    def broken(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]


def test_bad_arguments_write_nothing(tmp_path):
    target = tmp_path / "out.npz"
    with pytest.raises(ValueError, match="joints"):
        save_motion_npz(target, **_kwargs(joints=np.zeros((30, 5, 2))))
    with pytest.raises(ValueError, match="joints"):
        save_motion_npz(target, **_kwargs(joints=np.full((30, 5, 3), np.nan)))
    with pytest.raises(ValueError, match="keyframe_idx"):
        save_motion_npz(target, **_kwargs(keyframe_idx=[40]))
    with pytest.raises(ValueError, match="settings"):
        save_motion_npz(target, **_kwargs(settings={"f": object()}))
    with pytest.raises(ValueError, match="length"):
        save_motion_npz(target, **_kwargs(length=31))
    with pytest.raises(ValueError, match="features"):
        save_motion_npz(target, **_kwargs(features=np.zeros((12, 30))))
    with pytest.raises(TypeError, match="text"):
        save_motion_npz(target, **_kwargs(text=None))
    with pytest.raises(ValueError, match="fps"):
        save_motion_npz(target, **_kwargs(fps=0))
    assert list(tmp_path.iterdir()) == []


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_motion_npz(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(MotionFileError, match="bad.npz"):
        load_motion_npz(bad)
    good = save_motion_npz(tmp_path / "good.npz", **_kwargs())
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(MotionFileError, match="trunc.npz"):
        load_motion_npz(truncated)
    partial = tmp_path / "partial.npz"
    np.savez(partial, joints=np.zeros((3, 2, 3)))
    with pytest.raises(MotionFileError, match=r"partial\.npz.*'features'"):
        load_motion_npz(partial)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["settings_json"] = np.array([{"a": 1}], dtype=object)  # would need pickle to load
    np.savez(tmp_path / "obj.npz", **arrays)
    with pytest.raises(MotionFileError, match="obj.npz"):
        load_motion_npz(tmp_path / "obj.npz")
