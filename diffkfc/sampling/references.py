"""Keyframes from reference motions: frame indices into a clip → :class:`~diffkfc.model.Keyframes`.

A *source* names a reference motion; frames of the generated motion take the reference's
pose at the same frame index:

* ``clip.npz`` — a motion file we wrote (``diffkfc.io.save_motion_npz``; its ``features``
  are de-normalised features of the stored skeleton, or, when absent, they are computed
  from its ``joints``);
* ``walk.bvh`` — any BVH file: ``diffkfc.io.read_bvh`` → joint positions (matched to the
  model's skeleton by joint name, else in file order when the joint counts agree; a
  different joint count is a ``ValueError``), resampled to the skeleton's frame rate, →
  ``diffkfc.data.positions_to_features`` (``T`` positions give ``T − 1`` feature frames);
* ``dataset:<name>`` — a clip of a HumanML3D-format directory, by name (any split).

Specs on the command line are ``SRC:FRAMES`` with ``FRAMES`` a comma list (``0,40,80``)
or empty (then ``--rate`` picks evenly spaced frames). Every keyframe is validated —
index within the reference and the target length, feature size, finite values — before
any sampling starts.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

__all__ = ["KeyframeSpec", "ReferenceMotion", "parse_keyframe_spec", "parse_frames", "frames_at_rate",
           "load_reference", "keyframes_from_references", "body_part_keyframes"]

_DATASET = "dataset"


@dataclass(frozen=True)
class KeyframeSpec:
    """A parsed ``SRC:FRAMES``: ``kind`` is ``"npz"``, ``"bvh"`` or ``"dataset"``."""

    kind: str
    source: str
    frames: tuple[int, ...] | None  # None: pick with a rate

    def key(self) -> tuple[str, str]:
        return self.kind, self.source


@dataclass(frozen=True, eq=False)
class ReferenceMotion:
    """Normalised features ``[T, F]`` (the model's statistics) of a reference motion, and
    its placement ``[T, 5]`` (:func:`diffkfc.data.features_to_placement`: where each frame
    puts the body in the reference's canonical frame — frame 0's root at the origin,
    facing +z; a BVH is put in the canonical frame of its first frame), or ``None``."""

    name: str
    features: np.ndarray
    placement: np.ndarray | None = None

    @property
    def length(self) -> int:
        return int(self.features.shape[0])


def parse_frames(text: str, *, name: str = "keyframes") -> tuple[int, ...] | None:
    """``"0,40,80"`` → ``(0, 40, 80)``; ``""`` → ``None``. Negative or non-integer → ``ValueError``."""
    text = text.strip()
    if not text:
        return None
    out = []
    for part in text.split(","):
        part = part.strip()
        if not re.fullmatch(r"[+-]?\d+", part):
            raise ValueError(f"{name}: frame {part!r} is not an integer (expected e.g. 0,40,80)")
        v = int(part)
        if v < 0:
            raise ValueError(f"{name}: frame indices must be >= 0, got {v}")
        out.append(v)
    return tuple(sorted(set(out)))


def parse_keyframe_spec(spec: str, *, name: str = "--keyframes") -> KeyframeSpec:
    """Parse ``clip.npz:0,40,80``, ``file.bvh:10,50``, ``dataset:<clip name>:0,40`` (frames optional)."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"{name}: expected SRC:FRAMES (e.g. clip.npz:0,40,80), got {spec!r}")
    spec = spec.strip()
    if spec.startswith(_DATASET + ":"):
        rest = spec[len(_DATASET) + 1:]
        clip, _, frames = rest.partition(":")
        if not clip:
            raise ValueError(f"{name}: expected dataset:<clip name>:FRAMES, got {spec!r}")
        return KeyframeSpec(_DATASET, clip, parse_frames(frames, name=name))
    m = re.fullmatch(r"(.+?\.(npz|bvh))(?::(.*))?", spec, flags=re.I)
    if m is None:
        raise ValueError(f"{name}: source must be a .npz or .bvh file or dataset:<name>, got {spec!r}")
    return KeyframeSpec(m.group(2).lower(), m.group(1), parse_frames(m.group(3) or "", name=name))


def frames_at_rate(length: int, rate: float) -> tuple[int, ...]:
    """Evenly spaced keyframes, ``max(1, round(rate·length))`` of them, first and last included."""
    if not 0.0 < float(rate) <= 1.0:
        raise ValueError(f"rate must lie in (0, 1], got {rate}")
    from diffkfc.data.keyframe_masks import sample_keyframes

    mask = sample_keyframes(torch.tensor([int(length)]), rate=float(rate), mode="uniform")[0]
    return tuple(int(i) for i in mask.nonzero().flatten().tolist())


def _normalise(raw: np.ndarray, mean, std, source: str) -> np.ndarray:
    raw = np.asarray(raw, dtype=np.float32)
    if mean is None or std is None:
        return raw
    mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
    if raw.shape[-1] != mean.shape[0]:
        raise ValueError(f"{source}: features have size {raw.shape[-1]}, the model expects {mean.shape[0]}")
    return (raw - mean) / std


def _resample(pos: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    if abs(fps_in - fps_out) < 1e-6 or len(pos) < 2:
        return pos
    t_in = np.arange(len(pos)) / fps_in
    t_out = np.arange(0.0, t_in[-1] + 1e-9, 1.0 / fps_out)
    flat = pos.reshape(len(pos), -1)
    out = np.stack([np.interp(t_out, t_in, flat[:, k]) for k in range(flat.shape[1])], axis=1)
    return out.reshape(len(t_out), *pos.shape[1:])


def load_reference(spec: KeyframeSpec, *, skeleton, mean=None, std=None, data_root=None,
                   feature_dim: int | None = None) -> ReferenceMotion:
    """Load the reference motion of ``spec`` as normalised features of ``skeleton``."""
    from diffkfc.data.features import positions_to_features
    from diffkfc.data.skeleton import get_skeleton

    sk = get_skeleton(skeleton)
    feature_dim = sk.feature_size if feature_dim is None else feature_dim
    if spec.kind == "npz":
        from diffkfc.io import load_motion_npz

        rec = load_motion_npz(spec.source)
        n = rec.length
        if rec.features.shape[1] == feature_dim:
            raw = np.asarray(rec.features[:n])
        else:
            if rec.joints.shape[1] != sk.num_joints:
                raise ValueError(f"{spec.source}: motion has {rec.joints.shape[1]} joints, the model's skeleton "
                                 f"{sk.name!r} has {sk.num_joints}")
            raw = positions_to_features(np.asarray(rec.joints[:n], np.float64), sk)
    elif spec.kind == "bvh":
        from diffkfc.io import bvh_to_skeleton, read_bvh

        motion = read_bvh(spec.source)
        if len(motion.joint_names) != sk.num_joints:
            raise ValueError(f"{spec.source}: BVH skeleton has {len(motion.joint_names)} joints, the model's skeleton "
                             f"{sk.name!r} has {sk.num_joints}; retarget the motion to {sk.name!r} first")
        try:
            pos = bvh_to_skeleton(motion, sk)
        except ValueError:
            pos = motion.positions  # same count, different names: file order
        pos = _resample(np.asarray(pos, np.float64), float(motion.fps), float(sk.fps))
        if len(pos) < 2:
            raise ValueError(f"{spec.source}: BVH has {len(pos)} frame(s); need at least 2")
        raw = positions_to_features(pos, sk)
    elif spec.kind == _DATASET:
        raw, mean, std = _dataset_clip(spec.source, data_root, mean, std)
    else:
        raise ValueError(f"unknown keyframe source kind {spec.kind!r}")
    feats = _normalise(raw, mean, std, spec.source)
    if feats.ndim != 2 or feats.shape[1] != feature_dim:
        raise ValueError(f"{spec.source}: reference features must be [T, {feature_dim}], got {tuple(feats.shape)}")
    if not np.isfinite(feats).all():
        raise ValueError(f"{spec.source}: reference motion holds NaN/inf values")
    placement = reference_placement(raw, sk) if raw.shape[-1] == sk.feature_size else None
    return ReferenceMotion(name=spec.source, features=feats.astype(np.float32), placement=placement)


def reference_placement(raw: np.ndarray, skeleton) -> np.ndarray:
    """``[T, 5]`` placement of un-normalised features ``[T, F]`` in their canonical frame
    (the one function every keyframe source goes through)."""
    from diffkfc.data.features import features_to_placement

    return features_to_placement(torch.from_numpy(np.array(raw, np.float32)), skeleton).numpy()


def _dataset_clip(name: str, data_root, mean, std) -> np.ndarray:
    from diffkfc.data.humanml3d import MotionDataset, read_split

    if data_root is None:
        try:
            from diffkfc.data import ensure_deepmimic
        except ImportError as e:
            raise ValueError(f"dataset:{name}: no dataset directory given (--data-root)") from e
        data_root = ensure_deepmimic()
    root = Path(data_root)
    for split in ("train", "val", "test"):
        if not (root / f"{split}.txt").is_file():
            continue
        if name not in read_split(root, split):
            continue
        ds = MotionDataset(root, split, min_length=1, max_length=10**6, normalize=False, random_crop=False)
        if name in ds.names:
            return (np.asarray(ds.motion(name), np.float32), mean if mean is not None else ds.mean,
                    std if std is not None else ds.std)
    raise ValueError(f"dataset:{name}: unknown clip in {root} (no split lists it)")


def keyframes_from_references(refs: Sequence[ReferenceMotion | None], frames: Sequence[Sequence[int] | None],
                              lengths: Sequence[int], *, n_frames: int | None = None, feature_dim: int,
                              device=None, place: bool = True):
    """``Keyframes`` ``[B, N, D]``: row ``b`` has the reference's pose at each frame of ``frames[b]``,
    placed where the reference has it (``place=False``: pose-only keyframes).

    A ``None`` reference (or frame list) gives a row without keyframes. Raises
    ``ValueError`` naming the row for an index beyond the target length or the reference.
    """
    from diffkfc.model.keyframes import Keyframes

    b = len(lengths)
    if len(refs) != b or len(frames) != b:
        raise ValueError(f"refs ({len(refs)}), frames ({len(frames)}) and lengths ({b}) must have one entry per row")
    n = int(n_frames or max(lengths))
    mask = torch.zeros(b, n, dtype=torch.bool)
    values = torch.zeros(b, n, feature_dim)
    placement = torch.zeros(b, n, 5)
    placed = torch.zeros(b, n, dtype=torch.bool)
    for i, (ref, fr, length) in enumerate(zip(refs, frames, lengths)):
        if ref is None or not fr:
            continue
        if ref.features.shape[1] != feature_dim:
            raise ValueError(f"keyframes[{i}]: reference {ref.name} has feature size {ref.features.shape[1]}, "
                             f"the model expects {feature_dim}")
        for f in fr:
            if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 0:
                raise ValueError(f"keyframes[{i}]: frame indices must be ints >= 0, got {f!r}")
            if f >= length:
                raise ValueError(f"keyframes[{i}]: frame {f} is beyond the motion's length {length}")
            if f >= ref.length:
                raise ValueError(f"keyframes[{i}]: frame {f} is beyond the reference {ref.name} ({ref.length} frames)")
        idx = torch.tensor(list(fr), dtype=torch.long)
        vals = torch.from_numpy(np.ascontiguousarray(ref.features[list(fr)]))
        if not torch.isfinite(vals).all():
            raise ValueError(f"keyframes[{i}]: reference {ref.name} holds NaN/inf at the keyframes")
        mask[i, idx] = True
        values[i, idx] = vals
        if place and ref.placement is not None:
            placement[i, idx] = torch.from_numpy(np.ascontiguousarray(ref.placement[list(fr)]))
            placed[i, idx] = True
    if not bool(placed.any()):
        return Keyframes(mask, values).to(device)
    return Keyframes(mask, values, placement, placed).to(device)


def body_part_keyframes(reference: torch.Tensor, lengths: Sequence[int], skeleton, *, keep: str = "lower"):
    """Body-part editing: keep part ``keep`` of ``reference`` (``[B, N, D]`` normalised) on every
    real frame and regenerate the rest (paper: regenerate the upper body given the lower)."""
    from diffkfc.data.keyframe_masks import body_part_mask
    from diffkfc.model.keyframes import Keyframes

    if reference.dim() != 3:
        raise ValueError(f"reference must be [B, N, D], got {tuple(reference.shape)}")
    b, n, d = reference.shape
    part = body_part_mask(skeleton, keep).to(reference.device)
    if part.shape != (d,):
        raise ValueError(f"reference feature size {d} does not match skeleton's body-part mask ({part.shape[0]})")
    pad = torch.arange(n, device=reference.device)[None] < torch.as_tensor(list(lengths), device=reference.device)[:, None]
    mask = pad[..., None] & part[None, None]
    return Keyframes(mask, reference)
