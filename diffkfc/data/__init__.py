"""Motion data: skeletons, HumanML3D-style features, the dataset loader, the embedded
DeepMimic clips and keyframe sampling.  Imports only numpy and torch (pybullet is needed
only to convert the DeepMimic clips)."""
from .skeleton import SKELETONS, Skeleton, get_skeleton, skeleton_for_feature_size
from .features import (
    canonicalize_positions,
    facing_angles,
    feature_size,
    feature_slices,
    features_to_placement,
    features_to_positions,
    joint_feature_index,
    mirror_positions,
    placed_positions,
    positions_to_features,
    rotations_to_positions,
    PLACEMENT_CHANNELS,
    PLACEMENT_DIM,
)
from .humanml3d import (MotionBatch, MotionDataset, bucket_length, collate_motions, group_std, read_captions,
                        write_motion_dir)
from .keyframe_masks import body_part_mask, keyframe_count, sample_keyframes
from .deepmimic import (
    MissingDependencyError,
    convert_deepmimic,
    default_data_dir,
    ensure_deepmimic,
)

__all__ = [
    "SKELETONS", "Skeleton", "get_skeleton", "skeleton_for_feature_size",
    "canonicalize_positions", "facing_angles", "feature_size", "feature_slices",
    "features_to_positions", "joint_feature_index", "mirror_positions",
    "positions_to_features", "rotations_to_positions",
    "features_to_placement", "placed_positions", "PLACEMENT_CHANNELS", "PLACEMENT_DIM",
    "MotionBatch", "MotionDataset", "bucket_length", "collate_motions", "group_std", "read_captions",
    "write_motion_dir",
    "body_part_mask", "keyframe_count", "sample_keyframes",
    "MissingDependencyError", "convert_deepmimic", "default_data_dir", "ensure_deepmimic",
]
