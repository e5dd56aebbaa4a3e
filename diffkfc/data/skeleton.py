"""Skeleton definitions: joint names, kinematic tree, rest offsets, feet and facing joints."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree.

    Attributes:
        name: registry key (``"t2m"``, ``"kit"``, ``"deepmimic"``).
        joints: joint names, index order of every array of this skeleton.
        parents: ``parents[j]`` is the parent joint of ``j``; ``-1`` for the root (joint 0).
        offsets: rest-pose offset of each joint from its parent, metres, y up
            (``offsets[0]`` is ``(0, 0, 0)``).
        feet: foot joint indices used for foot-contact labels, ordered as
            ``(left..., right...)``.
        face_joints: ``(r_hip, l_hip, r_shoulder, l_shoulder)`` giving the facing direction.
        fps: native frame rate of data on this skeleton.
    """

    name: str
    joints: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: tuple[tuple[float, float, float], ...]
    feet: tuple[int, ...]
    face_joints: tuple[int, int, int, int]
    fps: float = 20.0

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def feature_size(self) -> int:
        """HumanML3D-style feature size: 4 + 9 (J - 1) + 3 J + len(feet)."""
        j = self.num_joints
        return 4 + 9 * (j - 1) + 3 * j + len(self.feet)

    # ------------------------------------------------------------------ helpers
    @property
    def children(self) -> tuple[tuple[int, ...], ...]:
        """``children[j]``: the joints whose parent is ``j``."""
        kids: list[list[int]] = [[] for _ in self.joints]
        for j, p in enumerate(self.parents):
            if p >= 0:
                kids[p].append(j)
        return tuple(tuple(k) for k in kids)

    @property
    def mirror_joints(self) -> tuple[int, ...]:
        """Joint permutation of a left/right mirror: ``left_x`` <-> ``right_x`` by name."""
        index = {n: i for i, n in enumerate(self.joints)}
        perm = []
        for name in self.joints:
            other = name
            for a, b in (("left", "right"), ("right", "left"), ("L", "R"), ("R", "L")):
                if name.startswith(a) and (b + name[len(a):]) in index:
                    other = b + name[len(a):]
                    break
            perm.append(index[other])
        return tuple(perm)

    def descendants(self, joint: int) -> tuple[int, ...]:
        """``joint`` and every joint below it in the tree."""
        out, stack = [], [joint]
        while stack:
            j = stack.pop()
            out.append(j)
            stack.extend(self.children[j])
        return tuple(sorted(out))

    @property
    def lower_body(self) -> tuple[int, ...]:
        """Root plus both legs (everything below the two hip joints of ``face_joints``)."""
        r_hip, l_hip = self.face_joints[0], self.face_joints[1]
        return tuple(sorted({0, *self.descendants(r_hip), *self.descendants(l_hip)}))

    def validate(self) -> None:
        """Raise ``ValueError`` if the definition is inconsistent."""
        j = len(self.joints)
        if len(self.parents) != j or len(self.offsets) != j:
            raise ValueError(f"skeleton {self.name!r}: joints, parents and offsets differ in length")
        if self.parents[0] != -1:
            raise ValueError(f"skeleton {self.name!r}: parents[0] must be -1 (root)")
        for c, p in enumerate(self.parents[1:], start=1):
            if not 0 <= p < c:
                raise ValueError(f"skeleton {self.name!r}: parents[{c}] = {p}; parents must precede children")
        for k in (*self.feet, *self.face_joints):
            if not 0 <= k < j:
                raise ValueError(f"skeleton {self.name!r}: joint index {k} out of range")


def _scaled(directions, lengths):
    out = [(0.0, 0.0, 0.0)]
    for d, n in zip(directions[1:], lengths):
        out.append(tuple(float(c) * n for c in d))
    return tuple(out)


# HumanML3D "t2m": the 22 SMPL body joints, kinematic chains
# [[0,2,5,8,11], [0,1,4,7,10], [0,3,6,9,12,15], [9,14,17,19,21], [9,13,16,18,20]],
# rest directions = official ``t2m_raw_offsets``; bone lengths measured on the official
# sample 012314 (every HumanML3D motion is retargeted to one target skeleton, so these are
# the dataset's bone lengths).  fid_l = [7, 10], fid_r = [8, 11], face = [2, 1, 17, 16].
_T2M_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
_T2M_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
_T2M_DIRS = (
    (0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, -1, 0), (0, 1, 0), (0, -1, 0),
    (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1),
    (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0),
)
_T2M_LENGTHS = (
    0.10307, 0.10988, 0.13157, 0.39362, 0.39019, 0.14319, 0.43243, 0.42564, 0.05736, 0.14338,
    0.14942, 0.21936, 0.13749, 0.14338, 0.10304, 0.13161, 0.12298, 0.25684, 0.26309, 0.26601,
    0.26988,
)

# KIT-ML: 21 joints, chains [[0,11,12,13,14,15], [0,16,17,18,19,20], [0,1,2,3,4], [3,5,6,7],
# [3,8,9,10]], rest directions = official ``kit_raw_offsets``, fid_l = [19, 20],
# fid_r = [14, 15], face = [11, 16, 5, 8].  KIT-ML data are in millimetres and 12.5 fps;
# the bone lengths below are typical human proportions in metres (the rotation features
# use only the rest directions; lengths serve synthetic motions and FK).
_KIT_NAMES = (
    "root", "BP", "BT", "BLN", "BUN", "RS", "RE", "RW", "LS", "LE", "LW",
    "RH", "RK", "RA", "RMrot", "RF", "LH", "LK", "LA", "LMrot", "LF",
)
_KIT_PARENTS = (-1, 0, 1, 2, 3, 3, 5, 6, 3, 8, 9, 0, 11, 12, 13, 14, 0, 16, 17, 18, 19)
_KIT_DIRS = (
    (0, 0, 0), (0, 1, 0), (0, 1, 0), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, -1, 0), (0, -1, 0),
    (-1, 0, 0), (0, -1, 0), (0, -1, 0), (1, 0, 0), (0, -1, 0), (0, -1, 0), (0, 0, 1),
    (0, 0, 1), (-1, 0, 0), (0, -1, 0), (0, -1, 0), (0, 0, 1), (0, 0, 1),
)
_KIT_LENGTHS = (
    0.10, 0.20, 0.25, 0.12, 0.18, 0.28, 0.25, 0.18, 0.28, 0.25,
    0.09, 0.42, 0.40, 0.07, 0.07, 0.09, 0.42, 0.40, 0.07, 0.07,
)

# DeepMimic humanoid (pybullet_data/humanoid/humanoid.urdf, loaded with globalScaling 0.25
# as pybullet's deep_mimic environment does).  Its rest pose faces +x with the right side
# at +z, y up.  The 15 URDF joints, plus three end points that the URDF only implies:
# ``head`` (centre of the neck link's sphere) and ``left/right_toe`` (front bottom edge of
# the foot box, i.e. on the sole), so that foot contacts and the floor are well defined.
_DM_SCALE = 0.25
_DM_NAMES = (
    "root", "chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder",
    "right_elbow", "right_wrist", "left_hip", "left_knee", "left_ankle", "left_shoulder",
    "left_elbow", "left_wrist", "head", "right_toe", "left_toe",
)
_DM_PARENTS = (-1, 0, 1, 0, 3, 4, 1, 6, 7, 0, 9, 10, 1, 12, 13, 2, 5, 11)
_DM_URDF_OFFSETS = (
    (0.0, 0.0, 0.0), (0.0, 0.944604, 0.0), (0.0, 0.895576, 0.0), (0.0, 0.0, 0.339548),
    (0.0, -1.686184, 0.0), (0.0, -1.639480, 0.0), (-0.0962, 0.974, 0.73244), (0.0, -1.099152, 0.0),
    (0.0, -1.035788, 0.0), (0.0, 0.0, -0.339548), (0.0, -1.686184, 0.0), (0.0, -1.639480, 0.0),
    (-0.0962, 0.974, -0.73244), (0.0, -1.099152, 0.0), (0.0, -1.035788, 0.0),
    (0.0, 0.7, 0.0), (0.534, -0.2, 0.0), (0.534, -0.2, 0.0),
)

SKELETONS: dict[str, Skeleton] = {
    "t2m": Skeleton(
        name="t2m", joints=_T2M_NAMES, parents=_T2M_PARENTS,
        offsets=_scaled(_T2M_DIRS, _T2M_LENGTHS), feet=(7, 10, 8, 11),
        face_joints=(2, 1, 17, 16), fps=20.0,
    ),
    "kit": Skeleton(
        name="kit", joints=_KIT_NAMES, parents=_KIT_PARENTS,
        offsets=_scaled(_KIT_DIRS, _KIT_LENGTHS), feet=(19, 20, 14, 15),
        face_joints=(11, 16, 5, 8), fps=12.5,
    ),
    "deepmimic": Skeleton(
        name="deepmimic", joints=_DM_NAMES, parents=_DM_PARENTS,
        offsets=tuple(tuple(c * _DM_SCALE for c in o) for o in _DM_URDF_OFFSETS),
        feet=(11, 17, 5, 16), face_joints=(3, 9, 6, 12), fps=20.0,
    ),
}


def get_skeleton(name: "str | Skeleton") -> Skeleton:
    """Look a skeleton up by name (a ``Skeleton`` passes through)."""
    if isinstance(name, Skeleton):
        return name
    try:
        return SKELETONS[name]
    except KeyError:
        raise ValueError(f"unknown skeleton {name!r}; expected one of {sorted(SKELETONS)}") from None


def skeleton_for_feature_size(size: int) -> Skeleton:
    """The registered skeleton whose feature size is ``size`` (263 -> t2m, 251 -> kit, ...)."""
    for sk in SKELETONS.values():
        if sk.feature_size == size:
            return sk
    sizes = {k: v.feature_size for k, v in SKELETONS.items()}
    raise ValueError(f"no skeleton has feature size {size}; known sizes: {sizes}")
