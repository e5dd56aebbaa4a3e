"""diffkfc.data.mocap on BVH: our own export round-trips, another library's BVH gives the
joints we expect, and Z-up / centimetre files give the same data as Y-up metres."""
import json

import numpy as np
import pytest

from diffkfc.data import SKELETONS, canonicalize_positions, positions_to_features
from diffkfc.data.mocap import MocapConvertConfig, bvh_sources, convert_mocap, read_bvh_clip, resolve_joint_map
from diffkfc.io.bvh import positions_to_bvh

from ._mocap_fixtures import T2M_FROM_MIXAMO, expected_positions, rig_motion, write_rig_bvh

T2M = SKELETONS["t2m"]


def convert(src, out, **kw):
    return convert_mocap(bvh_sources(src), out, MocapConvertConfig(**kw), fmt="bvh", progress=False)


def clip_arrays(root, name):
    return np.load(root / "new_joints" / f"{name}.npy"), np.load(root / "new_joint_vecs" / f"{name}.npy")


def test_own_export_of_a_dataset_clip_round_trips(tmp_path):
    pytest.importorskip("pybullet_data", reason="pybullet not installed")
    from diffkfc.data.deepmimic import clip_positions, list_clips, read_clip

    sk = SKELETONS["deepmimic"]
    frames, loops = read_clip(list_clips()["humanoid3d_walk"])
    p = clip_positions(frames, loops, tile_seconds=3.0)  # a dataset clip: 61 frames, 20 fps
    (tmp_path / "src").mkdir()
    positions_to_bvh(p, sk, tmp_path / "src" / "walk.bvh", fps=20.0)
    out = convert(tmp_path / "src", tmp_path / "out", skeleton="deepmimic")
    joints, feats = clip_arrays(out, "walk")
    assert np.abs(joints - canonicalize_positions(p, sk)[:-1]).max() <= 1e-3  # <= 1 mm
    np.testing.assert_allclose(feats, positions_to_features(p, sk), atol=1e-4)
    report = json.loads((out / "convert_report.json").read_text())
    assert report["converted"][0]["rig"] == "diffkfc_deepmimic" and report["failed"] == []
    assert report["converted"][0]["unit_scale"] == 0.01 and report["converted"][0]["unit_source"] == "detected"


def test_own_export_of_the_humanml3d_sample_round_trips(tmp_path, sample_dir):
    # real t2m joints: the children of the pelvis and of spine3 must fit one rotation each
    # (the exporter's old schematic rest put the hips 0.1 m and the collars 0.14 m off)
    p = np.load(sample_dir / "new_joints_012314.npy").astype(np.float64)
    (tmp_path / "src").mkdir()
    positions_to_bvh(p, T2M, tmp_path / "src" / "m.bvh", fps=20.0)
    out = convert(tmp_path / "src", tmp_path / "out", skeleton="t2m")
    joints, feats = clip_arrays(out, "m")
    err = np.linalg.norm(joints - canonicalize_positions(p, T2M)[:-1], axis=-1)
    assert err.max() <= 1e-3, f"max error {err.max() * 1000:.1f} mm at {T2M.joints[err.max(0).argmax()]}"
    np.testing.assert_allclose(feats, positions_to_features(p, T2M), atol=1e-4)
    assert json.loads((out / "convert_report.json").read_text())["converted"][0]["rig"] == "smpl"


def test_own_export_round_trip_t2m(tmp_path):
    # rigid FK of the t2m skeleton: the exporter reproduces it, so the reader must too
    rng = np.random.default_rng(1)
    t = 50
    off = np.asarray(T2M.offsets)
    p = np.zeros((t, T2M.num_joints, 3))
    p[:, 0] = np.stack([np.linspace(0, 1, t), np.full(t, 0.9), np.linspace(0, 0.5, t)], -1)
    angle = np.zeros((t, T2M.num_joints))  # each joint's global angle about z (a planar FK chain)
    angle[:, 0] = 0.2 * np.sin(np.linspace(0, 2, t))
    for j in range(1, T2M.num_joints):
        g = angle[:, T2M.parents[j]]
        c, s = np.cos(g), np.sin(g)
        p[:, j] = p[:, T2M.parents[j]] + np.stack([off[j, 0] * c - off[j, 1] * s, off[j, 0] * s + off[j, 1] * c,
                                                   np.full(t, off[j, 2])], -1)
        angle[:, j] = g + 0.3 * np.sin(np.linspace(0, 3, t) + rng.uniform(0, 6))
    positions_to_bvh(p, T2M, tmp_path / "m.bvh", fps=20.0)
    clip = read_bvh_clip(tmp_path / "m.bvh")
    jm = resolve_joint_map(clip.joint_names, "t2m", file=clip.file)
    assert jm.rig == "smpl"
    assert np.abs(jm.apply(clip.positions) / 100 - p).max() <= 1e-3


def test_bvhio_file_gives_expected_joints(tmp_path):
    root, aa = rig_motion(60)
    (tmp_path / "src").mkdir()
    write_rig_bvh(tmp_path / "src" / "walk_turn.bvh", root, aa, scale=100.0)  # centimetres
    want_all = expected_positions(root, aa)
    want = np.stack([want_all[T2M_FROM_MIXAMO[n]] for n in T2M.joints], 1)

    clip = read_bvh_clip(tmp_path / "src" / "walk_turn.bvh")
    assert clip.joint_names[0] == "mixamorig:Hips" and clip.fps == 20.0
    jm = resolve_joint_map(clip.joint_names, "t2m", file=clip.file)
    assert jm.rig == "mixamo"
    np.testing.assert_allclose(jm.apply(clip.positions) / 100.0, want, atol=1e-6)

    out = convert(tmp_path / "src", tmp_path / "out")
    joints, feats = clip_arrays(out, "walk_turn")
    np.testing.assert_allclose(joints, canonicalize_positions(want, T2M)[:-1], atol=1e-5)
    np.testing.assert_allclose(feats, positions_to_features(want, T2M), atol=1e-4)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["skeleton"] == "t2m" and meta["caption_source"] == ["file name"]
    assert (out / "texts" / "walk_turn.txt").read_text().startswith("walk turn#")


@pytest.mark.parametrize("variant", [{"z_up": True, "scale": 1.0}, {"z_up": False, "scale": 100.0},
                                     {"z_up": True, "scale": 100.0}])
def test_z_up_and_centimetres_match_y_up_metres(tmp_path, variant):
    root, aa = rig_motion(50, seed=3)
    for name, kw in (("ref", {"z_up": False, "scale": 1.0}), ("var", variant)):
        (tmp_path / name).mkdir()
        write_rig_bvh(tmp_path / name / "clip.bvh", root, aa, **kw)
    ref = convert(tmp_path / "ref", tmp_path / "ref_out")
    var = convert(tmp_path / "var", tmp_path / "var_out")
    for a, b in zip(clip_arrays(ref, "clip"), clip_arrays(var, "clip")):
        np.testing.assert_allclose(a, b, atol=1e-4)
    rep = json.loads((var / "convert_report.json").read_text())["converted"][0]
    assert rep["up"] == ("z" if variant["z_up"] else "y")
    assert rep["unit_scale"] == (0.01 if variant["scale"] == 100 else 1.0)


def test_given_up_and_unit_win_over_detection(tmp_path):
    root, aa = rig_motion(50)
    (tmp_path / "src").mkdir()
    write_rig_bvh(tmp_path / "src" / "c.bvh", root, aa, scale=100.0, z_up=True)
    ref = convert(tmp_path / "src", tmp_path / "a")
    given = convert(tmp_path / "src", tmp_path / "b", up="z", unit_scale=0.01)
    np.testing.assert_allclose(clip_arrays(ref, "c")[0], clip_arrays(given, "c")[0], atol=1e-6)
    wrong = convert(tmp_path / "src", tmp_path / "c", up="z", unit_scale=0.02)  # twice as tall
    assert np.abs(clip_arrays(wrong, "c")[0] - 2 * clip_arrays(ref, "c")[0]).max() < 1e-4
    rep = json.loads((given / "convert_report.json").read_text())["converted"][0]
    assert rep["unit_source"] == "given" and rep["up_source"] == "given"
