"""The viewer's data: compact joints, manifest records, the motions of a folder, errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffkfc.io import load_motion_npz
from diffkfc.viewer import NoMotionsError, collect_motions, decode_joints, encode_joints
from diffkfc.viewer.motions import read_manifest_records

from ._fixtures import sample_folder, write_manifest, write_motion


@pytest.mark.parametrize("scale, dtype", [(1.0, "i2"), (40.0, "i4")])
def test_joints_round_trip_to_the_millimetre(scale, dtype):
    rng = np.random.default_rng(0)
    joints = (rng.normal(size=(17, 5, 3)) * scale).astype(np.float32)
    blob = encode_joints(joints)
    assert blob["dtype"] == dtype and blob["shape"] == [17, 5, 3]
    back = decode_joints(blob)
    assert np.abs(back - joints).max() <= 0.0005 + 1e-6
    # whole millimetres: a value already on the grid comes back as it was
    assert np.allclose(decode_joints(encode_joints(np.round(joints, 3))), np.round(joints, 3), atol=1e-9)
    # base64 of 2 (int16) or 4 (int32) bytes a value
    assert len(blob["b64"]) == pytest.approx(4 / 3 * joints.size * int(dtype[1]), abs=4)


def test_folder_in_manifest_order_with_failed_jobs(tmp_path):
    out = sample_folder(tmp_path / "run")
    motions, failed = collect_motions(out)
    assert [m["id"] for m in motions] == ["walk", "walk_inpaint", "run"]
    assert failed == [{"id": "broken", "status": "error", "message": "line 4: length must be >= 1"}]
    walk = motions[0]
    rec = load_motion_npz(out / "walk.npz")
    assert walk["text"] == "a person walks forward" and walk["length"] == 40 and walk["seed"] == 1
    assert walk["keyframes"] == [0, 13, 26, 39] and walk["status"] == "ok" and walk["settings"]["mode"] == "diffkfc"
    assert walk["skeleton"] == "t2m" and len(walk["parents"]) == 22 and walk["parents"][0] == -1
    assert np.abs(decode_joints(walk["joints"]) - rec.joints).max() <= 0.0005 + 1e-6
    run = motions[2]
    assert run["skeleton"] == "deepmimic" and run["status"] == "skipped" and run["message"] == "outputs exist"
    json.dumps(motions, allow_nan=False)  # the page embeds them as JSON


def test_only_the_valid_frames_are_kept(tmp_path):
    from diffkfc.io import save_motion_npz

    joints = np.random.default_rng(1).normal(size=(30, 22, 3))
    save_motion_npz(tmp_path / "pad.npz", features=None, joints=joints, text="t", keyframe_idx=[3, 3, 1],
                    settings={}, seed=0, model_id="m", skeleton="t2m", fps=20.0, length=12)
    (m,), failed = collect_motions(tmp_path)
    assert m["joints"]["shape"] == [12, 22, 3] and m["length"] == 12 and m["keyframes"] == [1, 3]
    assert m["status"] == "-" and failed == []


def test_unknown_skeleton_draws_joints_only(tmp_path):
    from diffkfc.io import save_motion_npz

    save_motion_npz(tmp_path / "x.npz", features=None, joints=np.zeros((4, 3, 3)), text="t", keyframe_idx=[],
                    settings={}, seed=0, model_id="m", skeleton="my_rig", fps=30.0, length=4)
    (m,), _ = collect_motions(tmp_path)
    assert m["parents"] == [] and m["joint_names"] == ["joint0", "joint1", "joint2"] and m["fps"] == 30.0


def test_manifest_parts_latest_record_per_line(tmp_path):
    write_manifest(tmp_path, [{"id": "a", "status": "error", "message": "old"}])
    (tmp_path / "manifest.rank0.jsonl").write_text(
        json.dumps({"line": 1, "id": "a", "status": "ok", "time": 9.0}) + "\n" + '{"line": 2, "id": "b", "sta')
    assert [(r["id"], r["status"]) for r in read_manifest_records(tmp_path)] == [("a", "ok")]


def test_errors_name_the_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory: .*nowhere"):
        collect_motions(tmp_path / "nowhere")
    write_motion(tmp_path, "one")
    with pytest.raises(NotADirectoryError, match="one.npz"):
        collect_motions(tmp_path / "one.npz")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(NoMotionsError, match=r"empty holds no motions to view: no \.npz files"):
        collect_motions(empty)


def test_foreign_npz_is_skipped_with_a_warning(tmp_path):
    np.savez(tmp_path / "stats.npz", mean=np.zeros(3))
    with pytest.warns(UserWarning, match="stats.npz"), pytest.raises(NoMotionsError, match=r"1 \.npz file\(s\), none"):
        collect_motions(tmp_path)
    write_motion(tmp_path, "walk")
    with pytest.warns(UserWarning, match="skipping .*stats.npz"):
        motions, _ = collect_motions(tmp_path)
    assert [m["id"] for m in motions] == ["walk"]
