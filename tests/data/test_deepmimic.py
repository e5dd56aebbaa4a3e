import builtins
import json

import numpy as np
import pytest
import torch

from diffkfc.data import (
    SKELETONS, MotionDataset, canonicalize_positions, ensure_deepmimic, features_to_positions,
    positions_to_features,
)
from diffkfc.data.captions import CAPTIONS, mirror_caption

SK = SKELETONS["deepmimic"]


def recovered(root, name):
    f = np.load(root / "new_joint_vecs" / f"{name}.npy")
    return f, features_to_positions(torch.from_numpy(f).double(), SK).numpy()


def _extra_names(root):
    return set(json.loads((root / "meta.json").read_text()).get("extra", {}).get("clips", {}))


def test_directory_layout_and_size(deepmimic_dir):
    meta = json.loads((deepmimic_dir / "meta.json").read_text())
    assert meta["skeleton"] == "deepmimic" and meta["fps"] == 20
    total = sum(p.stat().st_size for p in deepmimic_dir.rglob("*") if p.is_file())
    # 40 DeepMimic clips ~5 MB; the 48 extra windows (when their sources are found) ~8 MB more
    assert total < (16 if _extra_names(deepmimic_dir) else 8) * 2 ** 20
    names = [l for l in (deepmimic_dir / "all.txt").read_text().split()]
    assert len([n for n in names if n not in _extra_names(deepmimic_dir)]) == 2 * 20
    for n in names:
        lines = (deepmimic_dir / "texts" / f"{n}.txt").read_text().strip().split("\n")
        assert len(lines) >= 3 and all(l.count("#") == 3 for l in lines)
    left = (deepmimic_dir / "texts" / "walker_turn_left0.txt").read_text()
    mirrored = (deepmimic_dir / "texts" / "M_walker_turn_left0.txt").read_text()
    assert "left" in left and "right" in mirrored and "left" not in mirrored.split("#")[0]
    assert mirror_caption("Turn LEFT then right") == "Turn RIGHT then left"


def test_split_by_source_clip(deepmimic_dir):
    train = set((deepmimic_dir / "train.txt").read_text().split())
    test = set((deepmimic_dir / "test.txt").read_text().split())
    assert train and test and not train & test
    src = lambda n: n.removeprefix("M_")  # noqa: E731
    assert not {src(n) for n in train} & {src(n) for n in test}
    # no test motion equals (up to float noise) a train motion
    tr = [np.load(deepmimic_dir / "new_joint_vecs" / f"{n}.npy") for n in sorted(train)]
    for n in test:
        x = np.load(deepmimic_dir / "new_joint_vecs" / f"{n}.npy")
        for y in tr:
            m = min(len(x), len(y))
            assert np.abs(x[:m] - y[:m]).mean() > 1e-3


def test_loader_reads_converted(deepmimic_dir):
    ds = MotionDataset(deepmimic_dir, "train", seed=0)
    assert ds.skeleton.name == "deepmimic" and ds.feature_dim == SK.feature_size
    n_extra = len(_extra_names(deepmimic_dir))  # every extra clip is in train
    assert len(ds) == 32 + n_extra and len(ds.all_captions()) >= 3 * 16
    it = ds[0]
    assert it["features"].shape == (it["length"], SK.feature_size) and it["length"] % 4 == 0
    assert len(MotionDataset(deepmimic_dir, "test")) == 8
    x = ds.motion("humanoid3d_walk", normalized=True)
    assert abs(float(np.mean(x))) < 1.0


def test_bone_lengths_constant(deepmimic_dir):
    off = np.linalg.norm(np.asarray(SK.offsets), axis=-1)[1:]
    for name in ("humanoid3d_walk", "humanoid3d_backflip", "M_humanoid3d_cartwheel", "humanoid3d_getup_faceup"):
        _, p = recovered(deepmimic_dir, name)
        bones = np.linalg.norm(p[:, 1:] - p[:, list(SK.parents[1:])], axis=-1)
        assert np.abs(bones - off).max() < 1e-4, name


def test_walk_and_run_touch_floor_and_move_forward(deepmimic_dir):
    feet = list(SK.feet)
    for name in ("humanoid3d_walk", "humanoid3d_run", "walker_0walk_forward", "M_humanoid3d_walk"):
        f, p = recovered(deepmimic_dir, name)
        toes = p[:, [17, 16], 1]
        assert abs(p[..., 1].min()) < 1e-4 and toes.min() < 0.01, name
        assert np.percentile(toes.min(1), 20) < 0.03  # a toe is on the floor most of the time
        disp = p[-1, 0] - p[0, 0]
        assert disp[2] > 5.0 and abs(disp[0]) < 0.3 * disp[2], (name, disp)  # forward = +z
        # contact labels: feet in contact are near the floor, and left/right alternate
        c = f[:, -4:] > 0.5
        assert (p[:, feet, 1][c] < 0.12).all()
        left, right = c[:, :2].any(1), c[:, 2:].any(1)
        phases = [("L" if a else "R") for a, b in zip(left, right) if a != b]
        changes = sum(1 for a, b in zip(phases, phases[1:]) if a != b)
        assert changes >= 8, (name, changes)


def test_round_trip_real_clips():
    pytest.importorskip("pybullet_data")
    from diffkfc.data.deepmimic import clip_positions, list_clips, read_clip

    clips = list_clips()
    worst = 0.0
    for name in ("humanoid3d_walk", "humanoid3d_backflip", "humanoid3d_roll", "humanoid3d_kick"):
        pos = clip_positions(*read_clip(clips[name]))
        f = positions_to_features(pos, SK)
        rec = features_to_positions(torch.from_numpy(f), SK).numpy()
        worst = max(worst, np.abs(rec - canonicalize_positions(pos, SK)[:-1]).max())
    assert worst < 1e-4, worst


def test_fk_matches_pybullet():
    pb = pytest.importorskip("pybullet")
    from diffkfc.data.deepmimic import _REV, _SPH, forward_kinematics, list_clips, read_clip

    frames, _ = read_clip(list_clips()["humanoid3d_cartwheel"])
    poses = frames[::40]
    ours = forward_kinematics(poses)
    cid = pb.connect(pb.DIRECT)
    try:
        import pybullet_data

        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        body = pb.loadURDF("humanoid/humanoid.urdf", globalScaling=0.25, physicsClientId=cid)
        jidx = {pb.getJointInfo(body, i, physicsClientId=cid)[1].decode(): i
                for i in range(pb.getNumJoints(body, physicsClientId=cid))}
        for t, f in enumerate(poses):
            w, x, y, z = f[4:8]
            pb.resetBasePositionAndOrientation(body, f[1:4].tolist(), [x, y, z, w], physicsClientId=cid)
            for n, c in _SPH.items():
                w, x, y, z = f[c:c + 4]
                pb.resetJointStateMultiDof(body, jidx[n], [x, y, z, w], physicsClientId=cid)
            for n, c in _REV.items():
                pb.resetJointState(body, jidx[n], f[c], physicsClientId=cid)
            for n in SK.joints[1:15]:
                ref = pb.getLinkState(body, jidx[n], computeForwardKinematics=1, physicsClientId=cid)[4]
                assert np.allclose(ours[t, SK.joints.index(n)], ref, atol=1e-4), (t, n)
    finally:
        pb.disconnect(cid)


def test_ensure_reuses_directory(deepmimic_dir):
    stamp = (deepmimic_dir / "meta.json").stat().st_mtime_ns
    assert ensure_deepmimic(deepmimic_dir, progress=False) == deepmimic_dir
    assert (deepmimic_dir / "meta.json").stat().st_mtime_ns == stamp


def test_missing_pybullet_message(monkeypatch, tmp_path):
    from diffkfc.data import MissingDependencyError, convert_deepmimic

    real = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("pybullet"):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r"pip install 'diffkfc\[data\]'") as e:
        convert_deepmimic(tmp_path / "x", progress=False)
    assert isinstance(e.value, MissingDependencyError)


def test_every_clip_has_captions():
    pytest.importorskip("pybullet_data")
    from diffkfc.data.deepmimic import list_clips

    assert set(list_clips()) == set(CAPTIONS)
