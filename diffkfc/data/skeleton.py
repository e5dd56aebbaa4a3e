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
