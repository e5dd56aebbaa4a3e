"""Bad mocap input: each case raises MocapError naming the file and line (or frame), and
in a folder conversion it is listed in convert_report.json while the other files convert."""
import json

import numpy as np
import pytest

from diffkfc.data import SKELETONS
from diffkfc.data.mocap import (
    MocapConvertConfig, MocapError, bvh_sources, convert_mocap, positions_sources, read_bvh_clip,
    read_positions_clip, resolve_joint_map,
)
from diffkfc.io.bvh import positions_to_bvh

DM = SKELETONS["deepmimic"]


def good_positions(t=60):
    """A deepmimic-skeleton motion standing on the floor and moving forward."""
    off = np.asarray(DM.offsets)
    rest = np.zeros((DM.num_joints, 3))
    for j in range(1, DM.num_joints):
        rest[j] = rest[DM.parents[j]] + off[j]
    rest[:, 1] -= rest[:, 1].min()
    p = np.repeat(rest[None], t, 0)
    p[..., 0] += np.linspace(0, 1.5, t)[:, None]
    return p


def write_good(path):
    positions_to_bvh(good_positions(), DM, path, fps=20.0)
    return path.read_text().splitlines()


def test_truncated_bvh_names_file_and_line(tmp_path):
    lines = write_good(tmp_path / "a.bvh")
    cut = tmp_path / "cut.bvh"
    cut.write_text("\n".join(lines[:-10]) + "\n")
    with pytest.raises(MocapError, match=r"cut\.bvh:\d+: file ends after 50 of 60 frames") as e:
        read_bvh_clip(cut)
    assert e.value.line == len(lines) - 10
    half = tmp_path / "half.bvh"
    last = lines[-1].split()
    half.write_text("\n".join(lines[:-1] + [" ".join(last[:5])]) + "\n")
    with pytest.raises(MocapError, match=rf"half\.bvh:{len(lines)}: frame 59 has 5 values"):
        read_bvh_clip(half)
    head = tmp_path / "head.bvh"
    motion = lines.index("MOTION")
    head.write_text("\n".join(lines[:motion // 2]) + "\n")
    with pytest.raises(MocapError, match=r"head\.bvh:\d+: no MOTION section"):
        read_bvh_clip(head)


def test_nan_frame_names_line(tmp_path):
    lines = write_good(tmp_path / "a.bvh")
    k = lines.index("MOTION") + 3 + 7  # frame 7
    parts = lines[k].split()
    parts[4] = "nan"
    lines[k] = " ".join(parts)
    (tmp_path / "nan.bvh").write_text("\n".join(lines) + "\n")
    with pytest.raises(MocapError, match=rf"nan\.bvh:{k + 1}: frame 7 has NaN/inf values"):
        read_bvh_clip(tmp_path / "nan.bvh")
    arr = good_positions()
    arr[12, 3] = np.nan
    np.savez(tmp_path / "nan.npz", positions=arr, joint_names=np.array(DM.joints), fps=20.0)
    with pytest.raises(MocapError, match=r"nan\.npz \(frame 12\): 1 frame\(s\) with NaN"):
        read_positions_clip(tmp_path / "nan.npz")


def test_zero_length_clip(tmp_path):
    lines = write_good(tmp_path / "a.bvh")
    motion = lines.index("MOTION")
    (tmp_path / "empty.bvh").write_text("\n".join(lines[:motion + 1] + ["Frames: 0", "Frame Time: 0.05"]) + "\n")
    with pytest.raises(MocapError, match=rf"empty\.bvh:{motion + 2}: zero-length clip"):
        read_bvh_clip(tmp_path / "empty.bvh")
    np.save(tmp_path / "empty.npy", np.zeros((0, DM.num_joints, 3)))
    with pytest.raises(MocapError, match=r"empty\.npy: zero-length clip"):
        read_positions_clip(tmp_path / "empty.npy", joint_names=DM.joints, fps=20)


def test_joint_missing_from_the_map(tmp_path):
    names = list(DM.joints)
    names[names.index("left_knee")] = "knee_L"
    with pytest.raises(MocapError, match=r"clip\.bvh:1: joint\(s\) missing for skeleton 'deepmimic'.*left_knee"):
        resolve_joint_map(names, "deepmimic", file="clip.bvh", where=1)
    # a --joint-map naming a joint the file lacks: the JSON file and the line of the entry
    jmap = tmp_path / "map.json"
    jmap.write_text('{\n  "root": "root",\n  "left_knee": "LeftKnee"\n}\n')
    from diffkfc.data.mocap.joint_maps import read_joint_map
    user, lines = read_joint_map(jmap)
    with pytest.raises(MocapError, match=r"map\.json:3: --joint-map maps 'left_knee' to 'LeftKnee'"):
        resolve_joint_map(names, "deepmimic", file="clip.bvh", user_map=user, user_lines=lines, user_file=str(jmap))
    # ... and with the user's entry the same names map
    jmap.write_text('{"left_knee": "knee_L"}')
    user, lines = read_joint_map(jmap)
    jm = resolve_joint_map(names, "deepmimic", file="clip.bvh", user_map=user, user_lines=lines, user_file=str(jmap))
    assert jm.weights[DM.joints.index("left_knee"), names.index("knee_L")] == 1.0


def test_bad_files_are_reported_and_do_not_stop_the_others(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    lines = write_good(src / "good.bvh")
    (src / "cut.bvh").write_text("\n".join(lines[:-30]) + "\n")
    renamed = "\n".join(lines).replace("JOINT left_knee", "JOINT knee_L")
    (src / "renamed.bvh").write_text(renamed + "\n")
    (src / "short.bvh").write_text("\n".join(lines[:lines.index("MOTION") + 1] + ["Frames: 20", "Frame Time: 0.05"]
                                             + lines[-20:]) + "\n")
    out = convert_mocap(bvh_sources(src), tmp_path / "out", MocapConvertConfig(skeleton="deepmimic"), fmt="bvh",
                        progress=False)
    report = json.loads((out / "convert_report.json").read_text())
    assert [c["clips"] for c in report["converted"]] == [["good"]]
    failed = {f["file"].rsplit("/", 1)[-1]: f for f in report["failed"]}
    assert set(failed) == {"cut.bvh", "renamed.bvh"}
    assert failed["cut.bvh"]["line"] == len(lines) - 30 and "truncated" in failed["cut.bvh"]["error"]
    assert "left_knee" in failed["renamed.bvh"]["error"] and failed["renamed.bvh"]["line"] == 1
    assert [s["file"].rsplit("/", 1)[-1] for s in report["skipped"]] == ["short.bvh"]
    assert (out / "all.txt").read_text().split() == ["good"]


def test_nothing_converted_is_an_error_with_the_report(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "bad.bvh").write_text("HIERARCHY\nROOT hips\n{\n")
    with pytest.raises(ValueError, match="no file converted"):
        convert_mocap(bvh_sources(src), tmp_path / "out", MocapConvertConfig(), fmt="bvh", progress=False)
    report = json.loads((tmp_path / "out" / "convert_report.json").read_text())
    assert report["failed"][0]["file"].endswith("bad.bvh") and report["failed"][0]["line"] is not None


def test_existing_output_is_not_overwritten(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_good(src / "a.bvh")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match="--out .*not empty.*--overwrite"):
        convert_mocap(bvh_sources(src), tmp_path / "out", MocapConvertConfig(), fmt="bvh", progress=False)
    assert (tmp_path / "out" / "keep.txt").is_file()
    convert_mocap(bvh_sources(src), tmp_path / "out", MocapConvertConfig(overwrite=True), fmt="bvh", progress=False)
    assert not (tmp_path / "out" / "keep.txt").exists()


def test_positions_need_names_and_fps(tmp_path):
    np.save(tmp_path / "p.npy", good_positions())
    with pytest.raises(MocapError, match=r"p\.npy: no joint names"):
        read_positions_clip(tmp_path / "p.npy", fps=20)
    with pytest.raises(MocapError, match=r"p\.npy: frame rate unknown"):
        read_positions_clip(tmp_path / "p.npy", joint_names=DM.joints)
    with pytest.raises(MocapError, match=r"18 joints in the array but 3 joint names"):
        read_positions_clip(tmp_path / "p.npy", joint_names=["a", "b", "c"], fps=20)
    (tmp_path / "p.joints.txt").write_text("\n".join(DM.joints))
    assert read_positions_clip(tmp_path / "p.npy", fps=20).joint_names == DM.joints
    sources = positions_sources(tmp_path, fps=20)
    out = convert_mocap(sources, tmp_path / "out", MocapConvertConfig(), fmt="positions", progress=False)
    assert json.loads((out / "meta.json").read_text())["skeleton"] == "deepmimic"  # auto: no t2m spine
