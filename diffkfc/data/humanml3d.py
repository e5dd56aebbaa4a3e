"""HumanML3D / KIT-ML directory format: reader (``MotionDataset``), batching, and writers.

Layout (as distributed)::

    root/new_joint_vecs/<name>.npy   features [T, F] float32 (263 t2m, 251 kit)
    root/texts/<name>.txt            one caption per line: caption#tokens#start#end
    root/Mean.npy, root/Std.npy      [F] normalisation statistics
    root/train.txt, val.txt, test.txt   motion names, one per line
    root/meta.json (optional)        {"skeleton": ..., "fps": ...} (written by our converters)

``MotionDataset`` follows the official T2M loader (``Text2MotionDatasetV2``):

* a caption with start/end tags (seconds, not both 0) becomes its own item, cut from the
  motion at ``int(tag * fps)``; the others share the whole motion;
* a motion (or cut) is kept when ``min_length <= len < max_length + unit_length`` (the
  official ``40 <= len < 200`` for t2m; KIT's minimum is 24);
* each ``__getitem__`` picks one caption at random, crops the motion to a multiple of
  ``unit_length`` frames (with probability 1/3 one unit shorter, as the official
  "single/single/double" coin), at a random start, and normalises with Mean/Std.

Choices: cut items are named ``<name>@<start>-<end>`` (frames) instead of the official
random letter prefix, so names are reproducible; ``fps`` is taken from ``meta.json`` or the
skeleton (the official code multiplies tags by 20 for KIT too, whose texts carry no tags).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from .skeleton import Skeleton, get_skeleton, skeleton_for_feature_size

SPLITS = ("train", "val", "test", "all", "train_val")


@dataclass(frozen=True)
class Caption:
    caption: str
    tokens: tuple[str, ...]
    start: float
    end: float


def parse_caption_line(line: str, path: "str | Path", lineno: int) -> Caption:
    """Parse ``caption#tokens#start#end``; errors name ``path:lineno``."""
    parts = line.rstrip("\n").strip().split("#")
    if len(parts) < 4:
        raise ValueError(f"{path}:{lineno}: caption line must be 'caption#tokens#start#end' "
                         f"(4 '#'-separated fields), got {line.strip()!r}")
    try:
        start, end = float(parts[2]), float(parts[3])
    except ValueError:
        raise ValueError(f"{path}:{lineno}: start/end tags must be numbers, got "
                         f"{parts[2]!r} and {parts[3]!r}") from None
    start = 0.0 if math.isnan(start) else start
    end = 0.0 if math.isnan(end) else end
    if not parts[0].strip():
        raise ValueError(f"{path}:{lineno}: empty caption")
    return Caption(parts[0].strip(), tuple(parts[1].split(" ")), start, end)


def read_captions(path: "str | Path") -> list[Caption]:
    path = Path(path)
    with open(path, encoding="utf-8") as fh:
        lines = fh.readlines()
    return [parse_caption_line(l, path, i) for i, l in enumerate(lines, 1) if l.strip()]


def format_caption_line(caption: str, tokens: "list[str] | tuple[str, ...]", start: float = 0.0, end: float = 0.0) -> str:
    if "#" in caption or "\n" in caption:
        raise ValueError(f"caption may not contain '#' or newlines: {caption!r}")
    return f"{caption}#{' '.join(tokens)}#{start}#{end}"


def read_split(root: "str | Path", split: str) -> list[str]:
    path = Path(root) / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"split file not found: {path}")
    with open(path, encoding="utf-8") as fh:
        return [l.strip() for l in fh if l.strip()]


def _load_stat(root: Path, fname: str) -> np.ndarray:
    path = root / fname
    if not path.is_file():
        raise FileNotFoundError(f"{fname} not found in dataset directory {root} (expected {path})")
    arr = np.load(path).astype(np.float32)
    if arr.ndim != 1:
        raise ValueError(f"{path}: expected a 1-D array [F], got shape {arr.shape}")
    return arr


def read_meta(root: "str | Path") -> dict:
    """``meta.json`` (or a one-word ``skeleton.txt``) of a dataset directory; ``{}`` if none."""
    root = Path(root)
    if (root / "meta.json").is_file():
        with open(root / "meta.json", encoding="utf-8") as fh:
            try:
                return json.load(fh)
            except json.JSONDecodeError as e:
                raise ValueError(f"{root / 'meta.json'}: invalid JSON ({e})") from None
    if (root / "skeleton.txt").is_file():
        return {"skeleton": (root / "skeleton.txt").read_text().strip()}
    return {}


def group_std(std: np.ndarray, skeleton: "Skeleton | str") -> np.ndarray:
    """HumanML3D's ``cal_mean_variance``: each feature group's std is replaced by the group's
    mean std (root rot vel, root lin vel, root y, ric, rot, vel, contacts)."""
    from .features import feature_slices

    s = feature_slices(skeleton)
    out = np.asarray(std, dtype=np.float64).copy()
    for k in ("root_rot_vel", "root_lin_vel", "root_y", "ric", "rot", "vel", "contacts"):
        out[s[k]] = out[s[k]].mean()
    return np.maximum(out, 1e-6).astype(np.float32)


@dataclass(frozen=True)
class MotionBatch:
    """A padded batch: ``features [B, N, F]`` (zeros after each length), ``lengths int64 [B]``,
    ``mask bool [B, N]`` (True on real frames), ``texts``, ``names``."""

    features: torch.Tensor
    lengths: torch.Tensor
    mask: torch.Tensor
    texts: list[str] = field(default_factory=list)
    names: list[str] = field(default_factory=list)

    def pin_memory(self) -> "MotionBatch":
        """The batch in page-locked host memory (``DataLoader(pin_memory=True)`` calls
        this): a later ``to(cuda, non_blocking=True)`` is then a true asynchronous copy,
        where one from pageable memory waits for the GPU to drain."""
        return MotionBatch(self.features.pin_memory(), self.lengths.pin_memory(), self.mask.pin_memory(),
                           list(self.texts), list(self.names))

    def to(self, device, non_blocking: bool = False) -> "MotionBatch":
        return MotionBatch(
            self.features.to(device, non_blocking=non_blocking),
            self.lengths.to(device, non_blocking=non_blocking),
            self.mask.to(device, non_blocking=non_blocking),
            list(self.texts), list(self.names),
        )

    def __len__(self) -> int:
        return int(self.lengths.shape[0])


def bucket_length(n: int, multiple: int, offset: int = 0, max_frames: "int | None" = None) -> int:
    """``n`` frames padded up so that ``frames + offset`` is a multiple of ``multiple`` (the
    tokens a model puts before the frames: ``DiffKFC.CONDITION_TOKENS``), but not past
    ``max_frames`` nor below ``n``."""
    if multiple < 1 or offset < 0:
        raise ValueError(f"bucket_length: multiple must be >= 1 and offset >= 0, got {multiple}, {offset}")
    off = offset % multiple
    padded = -(-(n + off) // multiple) * multiple - off
    return padded if max_frames is None else max(n, min(padded, int(max_frames)))


def collate_motions(items: list[dict], n_frames: "int | None" = None, *, pad_multiple: int = 0,
                    max_frames: "int | None" = None, pad_offset: int = 0) -> MotionBatch:
    """Stack ``MotionDataset`` items into a zero-padded :class:`MotionBatch`
    (``N = n_frames`` or the longest item; ``pad_multiple``: that rounded up so that
    ``N + pad_offset`` is a multiple of it, but not past ``max_frames`` nor below the longest
    item). ``pad_offset`` counts the tokens a model puts before the frames: with the
    decoder's two condition tokens (``DiffKFC.CONDITION_TOKENS``) a bucket of 32 pads to
    126 frames, 128 tokens, one attention tile, where 128 frames would give 130 tokens)."""
    if not items:
        raise ValueError("collate_motions needs at least one item")
    if pad_offset < 0:
        raise ValueError(f"collate_motions: pad_offset must be >= 0, got {pad_offset}")
    lengths = torch.tensor([int(it["length"]) for it in items], dtype=torch.int64)
    n = int(n_frames) if n_frames is not None else int(lengths.max())
    if pad_multiple and n_frames is None:
        n = bucket_length(n, int(pad_multiple), int(pad_offset), max_frames)
    if int(lengths.max()) > n:
        raise ValueError(f"n_frames={n} is shorter than the longest item ({int(lengths.max())})")
    f = items[0]["features"].shape[-1]
    feats = torch.zeros(len(items), n, f, dtype=torch.float32)
    for b, it in enumerate(items):
        x = torch.as_tensor(it["features"], dtype=torch.float32)
        feats[b, : x.shape[0]] = x[: int(it["length"])]
    mask = torch.arange(n)[None, :] < lengths[:, None]
    return MotionBatch(feats, lengths, mask, [it.get("text", "") for it in items],
                       [it.get("name", "") for it in items])


class MotionDataset(torch.utils.data.Dataset):
    """Text-motion pairs from a HumanML3D-format directory (HumanML3D, KIT-ML, or the
    converted DeepMimic clips).  See the module docstring for the rules.

    ``__getitem__`` returns ``{"name", "features" (float32 [T, F], normalised when
    ``normalize``), "length", "text"}``.

    Augmentation (training; both off by default, so HumanML3D runs match the official
    loader): ``crop="uniform"`` draws the crop length uniformly over
    ``[min_length, min(T, max_length)]`` (multiples of ``unit_length``) instead of the
    official near-full-length crop — for a few long clips, motions of every length;
    ``speed=(lo, hi)`` plays each draw at a random speed factor in that range (log-uniform):
    the features are linearly resampled in time and the velocity channels (root angular and
    linear velocity, joint velocities) multiplied by the factor, foot contacts re-thresholded
    at 0.5 — an approximation of re-deriving the features from resampled joints that is
    close for nearby frames at 20 fps.
    """

    def __init__(
        self,
        root: "str | os.PathLike",
        split: str = "train",
        *,
        min_length: "int | None" = None,
        max_length: int = 196,
        unit_length: int = 4,
        normalize: bool = True,
        skeleton: "Skeleton | str | None" = None,
        random_crop: bool = True,
        seed: "int | None" = None,
        crop: str = "official",
        speed: "tuple[float, float] | None" = None,
    ):
        if crop not in ("official", "uniform"):
            raise ValueError(f"crop must be 'official' or 'uniform', got {crop!r}")
        if speed is not None:
            speed = (float(speed[0]), float(speed[1]))
            if not 0 < speed[0] <= speed[1]:
                raise ValueError(f"speed must be (lo, hi) with 0 < lo <= hi, got {speed}")
        self.crop, self.speed = crop, speed
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset directory not found: {self.root}")
        if unit_length < 1:
            raise ValueError(f"unit_length must be >= 1, got {unit_length}")
        if max_length < unit_length:
            raise ValueError(f"max_length ({max_length}) must be >= unit_length ({unit_length})")
        self.split = split
        self._mean = _load_stat(self.root, "Mean.npy")
        self._std = _load_stat(self.root, "Std.npy")
        if self._mean.shape != self._std.shape:
            raise ValueError(f"{self.root}: Mean.npy {self._mean.shape} and Std.npy {self._std.shape} differ")
        if np.any(self._std <= 0) or not np.isfinite(self._std).all():
            raise ValueError(f"{self.root / 'Std.npy'}: std must be finite and > 0")
        meta = read_meta(self.root)
        if skeleton is not None:
            self._skeleton = get_skeleton(skeleton)
        elif "skeleton" in meta:
            self._skeleton = get_skeleton(meta["skeleton"])
        else:
            self._skeleton = skeleton_for_feature_size(self._mean.shape[0])
        if self._mean.shape[0] != self._skeleton.feature_size:
            raise ValueError(f"{self.root / 'Mean.npy'}: size {self._mean.shape[0]} does not match skeleton "
                             f"{self._skeleton.name!r} (feature size {self._skeleton.feature_size})")
        self.fps = float(meta.get("fps", self._skeleton.fps))
        if min_length is None:
            min_length = int(meta.get("min_length", 24 if self._skeleton.name == "kit" else 40))
        self.min_length, self.max_length, self.unit_length = int(min_length), int(max_length), int(unit_length)
        self.normalize, self.random_crop = normalize, random_crop
        self._seed = seed
        self._rng = None
        self._rng_owner = None
        self._load(read_split(self.root, split))
        if not self._items:
            raise ValueError(f"{self.root}: split {split!r} has no motion of length "
                             f"{self.min_length}..{self.max_length + self.unit_length - 1}")

    # ------------------------------------------------------------------ loading
    def _keep(self, n: int) -> bool:
        return self.min_length <= n < self.max_length + self.unit_length

    def _load(self, names: list[str]) -> None:
        items: list[dict] = []
        texts: dict[str, list[str]] = {}
        f = self._skeleton.feature_size
        for name in names:
            mpath = self.root / "new_joint_vecs" / f"{name}.npy"
            tpath = self.root / "texts" / f"{name}.txt"
            if not mpath.is_file():
                raise FileNotFoundError(f"motion {name!r} listed in {self.split}.txt not found: {mpath}")
            if not tpath.is_file():
                raise FileNotFoundError(f"captions of motion {name!r} not found: {tpath}")
            motion = np.load(mpath)
            if motion.ndim != 2 or motion.shape[1] != f:
                raise ValueError(f"{mpath}: features must be [T, {f}] for skeleton "
                                 f"{self._skeleton.name!r}, got shape {motion.shape}")
            if not np.isfinite(motion).all():
                raise ValueError(f"{mpath}: contains NaN or inf")
            motion = motion.astype(np.float32)
            whole: list[str] = []
            for cap in read_captions(tpath):
                if cap.start == 0.0 and cap.end == 0.0:
                    whole.append(cap.caption)
                    continue
                a, b = int(cap.start * self.fps), int(cap.end * self.fps)
                cut = motion[a:b]
                if not self._keep(len(cut)):
                    continue
                sub = f"{name}@{a}-{b}"
                if sub in texts:
                    texts[sub].append(cap.caption)
                    continue
                texts[sub] = [cap.caption]
                items.append({"name": sub, "motion": cut})
            if whole and self._keep(len(motion)):
                texts[name] = whole
                items.append({"name": name, "motion": motion})
        self._items = items
        self._texts = texts

    # ------------------------------------------------------------------ access
    @property
    def mean(self) -> np.ndarray:
        return self._mean

    @property
    def std(self) -> np.ndarray:
        return self._std

    @property
    def skeleton(self) -> Skeleton:
        return self._skeleton

    @property
    def feature_dim(self) -> int:
        return self._skeleton.feature_size

    @property
    def names(self) -> list[str]:
        return [it["name"] for it in self._items]

    def texts_of(self, name: str) -> list[str]:
        return list(self._texts[name])

    def nominal_lengths(self) -> np.ndarray:
        """Each item's length without random crops or speed changes (``int64 [len(self)]``):
        its whole length in units, at most ``max_length``. With HumanML3D's own crops an item
        comes out this long or one unit shorter; for length-grouped batches."""
        u = self.unit_length
        cap = (self.max_length // u) * u
        return np.array([min((len(it["motion"]) // u) * u, cap) for it in self._items], dtype=np.int64)

    def all_captions(self) -> list[str]:
        """Every distinct caption of the split, in first-seen order."""
        seen: dict[str, None] = {}
        for it in self._items:
            for t in self._texts[it["name"]]:
                seen.setdefault(t, None)
        return list(seen)

    def motion(self, name_or_index: "str | int", *, normalized: bool = False) -> np.ndarray:
        """The full (uncropped) features of an item, un-normalised unless asked."""
        if isinstance(name_or_index, str):
            idx = self.names.index(name_or_index)
        else:
            idx = int(name_or_index)
        m = self._items[idx]["motion"]
        return self.normalize_features(m) if normalized else m.copy()

    def normalize_features(self, x):
        if isinstance(x, torch.Tensor):
            return (x - torch.as_tensor(self._mean, device=x.device, dtype=x.dtype)) / torch.as_tensor(
                self._std, device=x.device, dtype=x.dtype)
        return ((np.asarray(x) - self._mean) / self._std).astype(np.float32)

    def denormalize_features(self, x):
        if isinstance(x, torch.Tensor):
            return x * torch.as_tensor(self._std, device=x.device, dtype=x.dtype) + torch.as_tensor(
                self._mean, device=x.device, dtype=x.dtype)
        return (np.asarray(x) * self._std + self._mean).astype(np.float32)

    def __len__(self) -> int:
        return len(self._items)

    def _generator(self) -> np.random.Generator:
        info = torch.utils.data.get_worker_info()
        owner = (os.getpid(), None if info is None else info.id)
        if self._rng is None or self._rng_owner != owner:
            wid = 0 if info is None else info.id + 1
            seed = self._seed if self._seed is not None else np.random.SeedSequence().entropy
            self._rng = np.random.default_rng([int(seed), wid])
            self._rng_owner = owner
        return self._rng

    def _at_speed(self, motion: np.ndarray, factor: float) -> np.ndarray:
        """``motion`` (raw features ``[T, F]``) played ``factor`` times as fast (see the class doc)."""
        n = len(motion)
        m = max(2, int(round((n - 1) / factor)) + 1)
        t = np.minimum(np.arange(m) * factor, n - 1)
        i0 = np.floor(t).astype(np.int64)
        i1 = np.minimum(i0 + 1, n - 1)
        w = (t - i0)[:, None].astype(np.float32)
        out = motion[i0] * (1 - w) + motion[i1] * w
        vel, contacts = _speed_channels(self._skeleton)
        out[:, vel] *= factor
        out[:, contacts] = (out[:, contacts] > 0.5).astype(np.float32)
        return out.astype(np.float32)

    def __getitem__(self, index: int) -> dict:
        item = self._items[index]
        motion = item["motion"]
        rng = self._generator()
        texts = self._texts[item["name"]]
        text = texts[int(rng.integers(len(texts)))]
        if self.random_crop and self.speed is not None:
            motion = self._at_speed(motion, float(np.exp(rng.uniform(*np.log(self.speed)))))
        n, u = len(motion), self.unit_length
        if self.random_crop and self.crop == "uniform":
            lo = max(u, (self.min_length + u - 1) // u * u)
            hi = min(n // u * u, (self.max_length // u) * u)
            m = int(rng.integers(lo // u, hi // u + 1)) * u if hi >= lo else hi
            start = int(rng.integers(n - m + 1))
        elif self.random_crop:
            units = n // u
            if u < 10 and rng.integers(3) == 2 and units > 1:  # official "double" coin
                units -= 1
            m = min(units * u, (self.max_length // u) * u)
            start = int(rng.integers(n - m + 1))
        else:
            m = min((n // u) * u, (self.max_length // u) * u)
            start = 0
        x = motion[start:start + m]
        if self.normalize:
            x = (x - self._mean) / self._std
        return {"name": item["name"], "features": torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)),
                "length": int(m), "text": text}


def _speed_channels(skeleton) -> tuple[np.ndarray, slice]:
    from .features import feature_slices

    sl = feature_slices(skeleton)
    vel = np.zeros(skeleton.feature_size, dtype=bool)
    for name in ("root_rot_vel", "root_lin_vel", "vel"):
        vel[sl[name]] = True
    return vel, sl["contacts"]


def replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished directory ``tmp`` to ``out`` (same file system); an existing ``out``
    is moved aside first, then removed."""
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


@contextmanager
def replacing_dir(out: "str | Path") -> Iterator[Path]:
    """A fresh temporary directory beside ``out`` (whose parent must exist) to write a
    dataset into; when the block ends without error it takes ``out``'s place
    (:func:`replace_dir`), otherwise it is removed."""
    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_motion_dir(
    root: "str | Path",
    motions: dict[str, np.ndarray],
    captions: dict[str, list[str]],
    splits: dict[str, list[str]],
    skeleton: "Skeleton | str",
    *,
    mean: "np.ndarray | None" = None,
    std: "np.ndarray | None" = None,
    meta: "dict | None" = None,
) -> Path:
    """Write a HumanML3D-format directory.  Mean/Std default to the train split's statistics
    with HumanML3D's per-group std averaging."""
    from .captions import tokenize

    sk = get_skeleton(skeleton)
    root = Path(root)
    (root / "new_joint_vecs").mkdir(parents=True, exist_ok=True)
    (root / "texts").mkdir(parents=True, exist_ok=True)
    for name, feats in motions.items():
        feats = np.asarray(feats, dtype=np.float32)
        if feats.ndim != 2 or feats.shape[1] != sk.feature_size:
            raise ValueError(f"motion {name!r}: features must be [T, {sk.feature_size}], got {feats.shape}")
        np.save(root / "new_joint_vecs" / f"{name}.npy", feats)
        lines = [format_caption_line(c, tokenize(c)) for c in captions[name]]
        (root / "texts" / f"{name}.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    for split, names in splits.items():
        (root / f"{split}.txt").write_text("".join(f"{n}\n" for n in names), encoding="utf-8")
    if mean is None or std is None:
        train = np.concatenate([motions[n] for n in splits.get("train", list(motions))], 0)
        mean = train.mean(0) if mean is None else mean
        std = group_std(train.std(0), sk) if std is None else std
    np.save(root / "Mean.npy", np.asarray(mean, dtype=np.float32))
    np.save(root / "Std.npy", np.asarray(std, dtype=np.float32))
    info = {"skeleton": sk.name, "fps": sk.fps, **(meta or {})}
    (root / "meta.json").write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return root
