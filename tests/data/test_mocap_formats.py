"""Acclaim ASF/AMC and positions readers, windows, captions and the split by source file."""
import csv
import json

import numpy as np
import pytest

from diffkfc.data import MotionDataset
from diffkfc.data.mocap import (
    MocapConvertConfig, MocapError, acclaim_sources, bvh_sources, convert_mocap, positions_sources,
    read_acclaim_clip,
)
from diffkfc.data.mocap.prepare import resample, windows

from ._mocap_fixtures import rig_motion, write_rig_bvh

ASF = """# tiny test skeleton
:version 1.10
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name lfemur
     direction 0 -1 0
     length 18
     axis 0 0 20  XYZ
    dof rx ry rz
  end
  begin
     id 2
     name ltibia
     direction 0 -1 0
     length 16
     axis 0 0 20  XYZ
    dof rx
  end
:hierarchy
  begin
    root lfemur
    lfemur ltibia
  end
"""


def amc(frames):
    out = [":FULLY-SPECIFIED", ":DEGREES"]
    for k, (knee_x, hip_x) in enumerate(frames, 1):
        out += [str(k), "root 1 2 3 0 0 0", f"lfemur {hip_x} 0 0", f"ltibia {knee_x}"]
    return "\n".join(out) + "\n"


def test_acclaim_forward_kinematics(tmp_path):
    (tmp_path / "s.asf").write_text(ASF)
    (tmp_path / "m.amc").write_text(amc([(0, 0), (90, 0), (0, -90)]))
    clip = read_acclaim_clip(tmp_path / "s.asf", tmp_path / "m.amc", fps=60)
    assert clip.joint_names == ("root", "lfemur", "ltibia", "ltibia_end") and clip.fps == 60
    assert clip.unit_scale == pytest.approx(0.0254 / 0.45)
    p = clip.positions
    np.testing.assert_allclose(p[:, 0], [[1, 2, 3]] * 3)
    np.testing.assert_allclose(p[0, 3], [1, 2 - 34, 3], atol=1e-9)  # straight leg down
    # knee +90 about the bone's x axis, which ``axis 0 0 20`` turns 20 degrees about z
    # (C M C^-1): the shin swings back to -z by 16 cos 20 and keeps its part along that axis
    shin = p[1, 3] - p[1, 2]
    assert np.linalg.norm(shin) == pytest.approx(16)
    assert shin[2] == pytest.approx(-16 * np.cos(np.radians(20)), abs=1e-6)
    axis = np.array([np.cos(np.radians(20)), np.sin(np.radians(20)), 0.0])
    assert shin @ axis == pytest.approx(np.array([0, -16, 0]) @ axis)
    # hip -90 about x (CMU's flexion sign): the leg points forward, +z
    leg = p[2, 3] - p[2, 1]
    assert leg[2] == pytest.approx(34 * np.cos(np.radians(20)), abs=1e-6)


def test_acclaim_errors_name_lines(tmp_path):
    (tmp_path / "s.asf").write_text(ASF)
    (tmp_path / "bad.amc").write_text(amc([(0, 0)]) + "2\nroot 1 2 3 0 0 0\nlfemur 0 0 0\nltibia x\n")
    with pytest.raises(MocapError, match=r"bad\.amc:10: bone 'ltibia': expected 1 numbers"):
        read_acclaim_clip(tmp_path / "s.asf", tmp_path / "bad.amc")
    (tmp_path / "cut.amc").write_text(amc([(0, 0)]) + "2\nroot 1 2 3 0 0 0\n")
    with pytest.raises(MocapError, match=r"cut\.amc:8: frame 1 lacks bone\(s\) \['lfemur', 'ltibia'\]"):
        read_acclaim_clip(tmp_path / "s.asf", tmp_path / "cut.amc")
    (tmp_path / "x.asf").write_text(ASF.replace("    lfemur ltibia", "    lfemur lknee"))
    with pytest.raises(MocapError, match=r"x\.asf:\d+: hierarchy names unknown bone 'lknee'"):
        read_acclaim_clip(tmp_path / "x.asf", tmp_path / "bad.amc")
    (tmp_path / "e.amc").write_text(":DEGREES\n")
    with pytest.raises(MocapError, match=r"e\.amc:1: zero-length clip"):
        read_acclaim_clip(tmp_path / "s.asf", tmp_path / "e.amc")
    assert acclaim_sources(tmp_path, asf=tmp_path / "s.asf")[0].rel == "bad.amc"


def test_resample_and_windows():
    p = np.arange(13, dtype=float)[:, None, None] * np.ones((1, 2, 3))  # 12 frames at 120 fps = 0.1 s
    r = resample(p, 120.0, 20.0)
    np.testing.assert_allclose(r[:, 0, 0], [0, 6, 12])
    r = resample(p, 120.0, 50.0)
    np.testing.assert_allclose(r[:, 0, 0], np.arange(6) * 2.4)
    assert windows(100, 196, 98) == [(0, 100)]
    assert windows(197, 196, 98) == [(0, 197)]
    assert windows(400, 196, 98) == [(0, 197), (98, 295), (196, 393), (203, 400)]


def test_long_clip_windows_captions_and_split(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name, frames in (("long_walk", 400), ("a_b", 60), ("c", 60), ("d", 60)):
        root, aa = rig_motion(frames, seed=len(name))
        write_rig_bvh(src / f"{name}.bvh", root, aa, scale=100.0)
    with open(tmp_path / "caps.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "caption"])
        w.writerow(["long_walk.bvh", "a person walks and turns."])
        w.writerow(["long_walk", "someone walks in a curve."])
    cfg = MocapConvertConfig(captions=str(tmp_path / "caps.csv"), mirror=True, test_fraction=0.25, val_fraction=0.25)
    out = convert_mocap(bvh_sources(src), tmp_path / "out", cfg, fmt="bvh", progress=False)
    meta = json.loads((out / "meta.json").read_text())
    wins = meta["clips_by_source_file"]["long_walk.bvh"]
    assert wins == sorted([f"{p}long_walk_w{k:03d}" for p in ("", "M_") for k in range(4)])
    for n in wins:
        assert np.load(out / "new_joint_vecs" / f"{n}.npy").shape[0] <= 196
    assert (out / "texts" / "long_walk_w000.txt").read_text().split("\n")[0].startswith("a person walks and turns.#")
    assert (out / "texts" / "a_b.txt").read_text().startswith("a b#")  # the file name, stated as such
    rep = json.loads((out / "convert_report.json").read_text())
    assert {c["caption_source"] for c in rep["converted"]} == {"csv", "file name"}
    splits = {s: set((out / f"{s}.txt").read_text().split()) for s in ("train", "val", "test")}
    for names in meta["clips_by_source_file"].values():  # every source file's clips in one split
        assert sum(set(names) <= splits[s] for s in splits) == 1
    assert all(splits.values()) and not (splits["train"] & splits["test"])
    ds = MotionDataset(out, "all", random_crop=False)
    assert len(ds) == 2 * (4 + 3) and ds.skeleton.name == "t2m"


def test_positions_npz_with_texts_folder(tmp_path):
    root, aa = rig_motion(90)
    from ._mocap_fixtures import T2M_FROM_MIXAMO, expected_positions
    from diffkfc.data import SKELETONS
    pos = expected_positions(root, aa)
    names = list(pos)
    arr = np.stack([pos[n] for n in names], 1) * 1000.0  # millimetres
    arr = np.stack([arr[..., 0], -arr[..., 2], arr[..., 1]], -1)  # z up
    (tmp_path / "src").mkdir()
    np.savez(tmp_path / "src" / "take1.npz", positions=arr, joint_names=np.array(names), fps=40.0)
    (tmp_path / "texts").mkdir()
    (tmp_path / "texts" / "take1.txt").write_text("a person walks forward.#a/DET#0.0#0.0\nsomeone walks.\n")
    out = convert_mocap(positions_sources(tmp_path / "src"), tmp_path / "out",
                        MocapConvertConfig(captions=str(tmp_path / "texts")), fmt="positions", progress=False)
    rep = json.loads((out / "convert_report.json").read_text())["converted"][0]
    assert (rep["up"], rep["unit_scale"], rep["source_fps"], rep["rig"]) == ("z", 0.001, 40.0, "mixamo")
    assert rep["frames"] == 44 and rep["captions"] == ["a person walks forward.", "someone walks."]
    t2m = SKELETONS["t2m"]
    want = np.stack([pos[T2M_FROM_MIXAMO[n]] for n in t2m.joints], 1)[::2]
    from diffkfc.data import canonicalize_positions
    np.testing.assert_allclose(np.load(out / "new_joints" / "take1.npy"), canonicalize_positions(want, t2m)[:-1],
                               atol=1e-5)
