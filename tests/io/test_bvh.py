"""BVH writer/reader: FK round trip, parse by the PyPI ``bvh`` and ``bvhio`` packages,
hand-made files."""
from __future__ import annotations

import numpy as np
import pytest

from diffkfc.io import bvh_to_skeleton, positions_to_bvh, read_bvh
from diffkfc.data.rotations import continuous_euler, euler_to_matrix, matrix_to_euler, swing_rotations
from tests.io._motions import CHAIN, ODD, SKELETONS, T2M_LIKE, fk_motion, registry_skeleton

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    rng = np.random.default_rng(1)
    angles = rng.uniform(-np.pi, np.pi, (500, 3))
    angles[:, 1] /= 2
    angles[:5, 1] = np.pi / 2  # gimbal lock
    rot = euler_to_matrix(angles, order)
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(rot, order), order), rot, atol=1e-9)


@pytest.mark.parametrize("order", ["auto", "ZYX", "ZXY"])
@pytest.mark.parametrize("skeleton", SKELETONS, ids=lambda s: s.name)
def test_round_trip_under_1cm(tmp_path, skeleton, order):
    pos = fk_motion(skeleton, frames=80, seed=len(skeleton.joints))
    path = positions_to_bvh(pos, skeleton, tmp_path / "m.bvh", fps=skeleton.fps, order=order)
    motion = read_bvh(path)
    assert motion.fps == skeleton.fps
    err = np.abs(bvh_to_skeleton(motion, skeleton) - pos).max()
    assert err < 0.01, f"max error {err * 100:.3f} cm"
    assert err < 1e-4  # rigid motion: exact up to the printed digits


@pytest.mark.parametrize("name", ["t2m", "kit", "deepmimic"])
def test_round_trip_registry_skeletons(tmp_path, name):
    skeleton = registry_skeleton(name)
    pos = fk_motion(skeleton, frames=60, seed=3)
    motion = read_bvh(positions_to_bvh(pos, skeleton, tmp_path / "m.bvh", fps=20))
    assert np.abs(bvh_to_skeleton(motion, skeleton) - pos).max() < 0.01


def _children_unlike_rest(tmp_path, frames, order="auto"):
    # a rigid motion whose pelvis and chest children lie as in real data (hips down and
    # sideways, collars up and sideways), written on the registry t2m skeleton, whose
    # schematic rest has them along +-x: the children of one joint share its rotation
    pos = fk_motion(T2M_LIKE, frames=frames, seed=4)
    return pos, positions_to_bvh(pos, registry_skeleton("t2m"), tmp_path / "m.bvh", fps=20, order=order)


@pytest.mark.parametrize("order", ["auto", "ZYX"])
def test_children_of_one_joint_fit_one_rotation(tmp_path, order):
    pos, path = _children_unlike_rest(tmp_path, 80, order)
    motion = read_bvh(path)
    err = np.linalg.norm(bvh_to_skeleton(motion, T2M_LIKE) - pos, axis=-1)
    assert err.max() <= 1e-3, f"max error {err.max() * 1000:.1f} mm at {T2M_LIKE.joints[err.max(0).argmax()]}"
    # the rest pose is the motion's own child configuration, turned onto the skeleton's rest
    offsets = dict(zip(motion.joint_names, motion.offsets))
    np.testing.assert_allclose(offsets["left_hip"], [0.1, -0.05, 0], atol=1e-4)
    np.testing.assert_allclose(offsets["spine1"], [0, 0.1, 0], atol=1e-4)


def test_bvhio_reads_the_same_joints(tmp_path):
    bvhio = pytest.importorskip("bvhio", reason="bvhio not installed (pip install 'diffkfc[test]')")
    pos, path = _children_unlike_rest(tmp_path, 20)
    root = bvhio.readAsHierarchy(str(path))
    got = np.zeros_like(pos)
    for t in range(len(pos)):
        root.loadPose(t)
        world = {j.Name: tuple(j.PositionWorld) for j, _, _ in root.layout()}
        got[t] = [world[n] for n in T2M_LIKE.joints]
    assert np.linalg.norm(got / 100 - pos, axis=-1).max() <= 1e-3


def test_continuous_euler_keeps_rotations():
    rng = np.random.default_rng(2)
    rot = euler_to_matrix(np.cumsum(rng.normal(0, 0.3, (300, 3)), axis=0), "ZYX")
    angles = continuous_euler(matrix_to_euler(rot, "ZYX"))
    np.testing.assert_allclose(euler_to_matrix(angles, "ZYX"), rot, atol=1e-9)
    assert np.abs(np.diff(angles, axis=0)).max() < np.radians(90)


def test_swing_rotations_continuous_through_the_antipode():
    theta = np.linspace(0, 2 * np.pi, 400)  # the bone swings over the top and back round
    target = np.stack([np.sin(theta), np.cos(theta), 0.3 * np.sin(3 * theta)], axis=-1)
    target /= np.linalg.norm(target, axis=-1, keepdims=True)
    rot = swing_rotations(np.array([0.0, 1.0, 0.0]), target)
    np.testing.assert_allclose(rot @ np.array([0.0, 1.0, 0.0]), target, atol=1e-9)
    step = np.einsum("tij,tij->t", rot[1:], rot[:-1])  # trace(R_t^T R_t+1)
    assert np.degrees(np.arccos(np.clip((step - 1) / 2, -1, 1))).max() < 15


def test_auto_order_gives_smooth_channels(tmp_path):
    pos = fk_motion(T2M_LIKE, frames=200, seed=0)  # the root turns a full circle
    text = positions_to_bvh(pos, T2M_LIKE, tmp_path / "m.bvh", fps=20).read_text()
    values = np.loadtxt(text.split("Frame Time:")[1].splitlines()[1:])
    assert np.abs(np.diff(values[:, 3:], axis=0)).max() < 45  # degrees per frame


def test_non_rigid_motion_error_stays_local(tmp_path):
    # bone lengths jitter by ~2 mm per coordinate; errors must not add up along chains
    pos = fk_motion(T2M_LIKE, frames=80, seed=5) + np.random.default_rng(0).normal(0, 0.002, (80, 22, 3))
    motion = read_bvh(positions_to_bvh(pos, T2M_LIKE, tmp_path / "m.bvh", fps=20))
    err = np.linalg.norm(bvh_to_skeleton(motion, T2M_LIKE) - pos, axis=-1)
    assert err.max() < 0.02 and err.mean() < 0.005


def test_parses_with_pypi_bvh(tmp_path):
    bvh = pytest.importorskip("bvh")
    pos = fk_motion(T2M_LIKE, frames=25, seed=2)
    text = positions_to_bvh(pos, T2M_LIKE, tmp_path / "m.bvh", fps=20, order="ZYX").read_text()
    parsed = bvh.Bvh(text)
    assert sorted(parsed.get_joints_names()) == sorted(T2M_LIKE.joints)
    assert parsed.nframes == 25 and abs(parsed.frame_time - 0.05) < 1e-9
    assert parsed.joint_channels("pelvis") == ["Xposition", "Yposition", "Zposition",
                                               "Zrotation", "Yrotation", "Xrotation"]
    assert parsed.joint_channels("left_wrist") == ["Zrotation", "Yrotation", "Xrotation"]
    root = parsed.frames_joint_channels("pelvis", ["Xposition", "Yposition", "Zposition"])
    np.testing.assert_allclose(np.asarray(root, float) / 100, pos[:, 0], atol=1e-6)
    # leaf joints are JOINTs that carry only an End Site, so they keep their names
    assert parsed.get_joint("head").children[-1].value == ["End", "Site"]
    auto = bvh.Bvh(positions_to_bvh(pos, T2M_LIKE, tmp_path / "a.bvh", fps=20).read_text())
    for name in T2M_LIKE.joints:
        rotations = auto.joint_channels(name)[-3:]
        assert sorted(rotations) == ["Xrotation", "Yrotation", "Zrotation"]


def test_names_with_spaces_are_sanitised(tmp_path):
    text = positions_to_bvh(fk_motion(ODD, 5), ODD, tmp_path / "m.bvh", fps=25).read_text()
    assert "JOINT left_tip" in text
    assert bvh_to_skeleton(read_bvh(tmp_path / "m.bvh"), ODD).shape == (5, 7, 3)


HAND_MADE = """HIERARCHY
ROOT Hips
{
  OFFSET 1.0 2.0 3.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Arm
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 5.0 0.0 0.0
    }
  }
  JOINT Leg
  {
    OFFSET 0.0 -10.0 0.0
    CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0.0 -4.0 0.0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0  0 0 0  0 -10 0 0 0 0
10 20 30 90 0 0  0 0 90  0 -20 0 0 0 0
"""


def test_read_hand_written_bvh(tmp_path):
    path = tmp_path / "hand.bvh"
    path.write_text(HAND_MADE)
    m = read_bvh(path, scale=1.0)
    assert m.joint_names == ("Hips", "Arm", "Leg") and m.parents.tolist() == [-1, 0, 0]
    assert m.fps == 30.0
    np.testing.assert_allclose(m.offsets, [[1, 2, 3], [0, 10, 0], [0, -10, 0]])
    # frame 0: rest pose, root at its channel position (the OFFSET is not added)
    np.testing.assert_allclose(m.positions[0], [[0, 0, 0], [0, 10, 0], [0, -10, 0]], atol=1e-9)
    # frame 1: root at (10, 20, 30), turned +90 deg about z: local +y -> world -x
    np.testing.assert_allclose(m.positions[1], [[10, 20, 30], [0, 20, 30], [30, 20, 30]], atol=1e-9)
    ends = read_bvh(path, scale=1.0, include_end_sites=True)
    assert ends.joint_names == ("Hips", "Arm", "Arm_End", "Leg", "Leg_End")
    assert ends.parents.tolist() == [-1, 0, 1, 0, 3]
    # Arm_End: the arm turns +90 deg about z (after the root's), end offset +x -> +y in the
    # arm frame, then -x in the world: (0, 20, 30) + (-5, 0, 0)
    np.testing.assert_allclose(ends.positions[1, 2], [-5, 20, 30], atol=1e-9)
    np.testing.assert_allclose(ends.positions[1, 4], [30 + 4, 20, 30], atol=1e-9)
    assert read_bvh(path).positions[1, 0, 0] == pytest.approx(0.1)  # default scale: cm -> m


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_bvh(tmp_path / "missing.bvh")
    bad = tmp_path / "bad.bvh"
    bad.write_text(HAND_MADE.replace("Frames: 2", "Frames: 3"))
    with pytest.raises(ValueError, match=r"bad\.bvh.*3 frames"):
        read_bvh(bad)
    bad.write_text(HAND_MADE.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"))
    with pytest.raises(ValueError, match="wrotation"):
        read_bvh(bad)
    bad.write_text(HAND_MADE.split("MOTION")[0])
    with pytest.raises(ValueError, match="MOTION"):
        read_bvh(bad)


def test_bvh_to_skeleton_reports_missing(tmp_path):
    path = tmp_path / "hand.bvh"
    path.write_text(HAND_MADE)
    with pytest.raises(ValueError, match="tip"):
        bvh_to_skeleton(read_bvh(path), CHAIN)
    m = read_bvh(path, include_end_sites=True)
    out = bvh_to_skeleton(m, CHAIN, name_map={"root": "hips", "a": "Arm", "b": "Arm_End", "tip": "Leg_End"})
    assert out.shape == (2, 4, 3)


def test_bad_inputs(tmp_path):
    pos = fk_motion(CHAIN, 10)
    with pytest.raises(ValueError, match="joints"):
        positions_to_bvh(pos[..., :2], CHAIN, tmp_path / "a.bvh", fps=20)
    with pytest.raises(ValueError, match="joints.*4"):
        positions_to_bvh(pos[:, :3], CHAIN, tmp_path / "a.bvh", fps=20)
    pos[3, 1, 2] = np.nan
    with pytest.raises(ValueError, match="joints.*NaN"):
        positions_to_bvh(pos, CHAIN, tmp_path / "a.bvh", fps=20)
    with pytest.raises(ValueError, match="fps"):
        positions_to_bvh(fk_motion(CHAIN, 10), CHAIN, tmp_path / "a.bvh", fps=-1)
    with pytest.raises(ValueError, match="order"):
        positions_to_bvh(fk_motion(CHAIN, 10), CHAIN, tmp_path / "a.bvh", fps=20, order="ZZY")
    assert list(tmp_path.iterdir()) == []
