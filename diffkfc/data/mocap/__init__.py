"""Your own motion capture -> training data: BVH, Acclaim ASF/AMC and joint-position arrays
read to global joint positions, joints mapped by name to a target skeleton (``t2m`` or
``deepmimic``; built-in maps for CMU, Mixamo, LAFAN1-style and SMPL-like rigs, or a JSON
map), Y-up metres at the target frame rate, written as a HumanML3D-layout directory with
a ``convert_report.json`` of every file that failed (file and line) or was skipped.

``diffkfc convert bvh|acclaim|positions`` is the command line; :func:`convert_mocap` with
:func:`bvh_sources` / :func:`acclaim_sources` / :func:`positions_sources` the API.
"""
from .acclaim import read_acclaim_clip, read_amc, read_asf
from .build import REPORT_NAME, MocapConvertConfig, MocapSource, convert_mocap
from .bvh import read_bvh_clip
from .clip import MocapClip
from .errors import MocapError
from .joint_maps import RIGS, JointMap, normalize_name, resolve_joint_map
from .positions import read_positions_clip
from .sources import acclaim_sources, bvh_sources, positions_sources

__all__ = [
    "MocapClip", "MocapError", "MocapConvertConfig", "MocapSource", "REPORT_NAME", "RIGS", "JointMap",
    "convert_mocap", "bvh_sources", "acclaim_sources", "positions_sources", "read_bvh_clip",
    "read_acclaim_clip", "read_asf", "read_amc", "read_positions_clip", "normalize_name", "resolve_joint_map",
]
