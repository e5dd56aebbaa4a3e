"""Evaluation (``diffkfc eval``, :mod:`diffkfc.cli.eval`): sample a checkpoint on a dataset split and print a Table 2-style table.

For each repeat, keyframes are drawn at ``--rate`` for every test motion, each mode in
``--modes`` samples the motions from their captions and keyframes, and the samples and
the ground truth are converted to joints (``diffkfc.data.features_to_positions``) for the
joint-space metrics of :mod:`diffkfc.metrics.motion`:

* ``ADE`` (m): best of ``--samples-per-motion`` samples, non-keyframe frames;
* ``K-Err`` (m): at the keyframes (mean over samples);
* ``KS`` (m/s²): joint acceleration at each keyframe and its two neighbours;
* ``Skate``: GMD foot-skating ratio;
* ``Div (joints)`` (m): Diversity of joint-space descriptors (not T2M's Diversity).

The ``Real`` row scores the ground truth at the same keyframes (the "→" target of KS).
FID, R-Precision and the T2M Diversity need a text–motion evaluator (``--evaluator``). By
default (``auto``) the shipped contrastive evaluator (:mod:`diffkfc.metrics.contrastive`)
scores data of its skeleton (the embedded DeepMimic clips); otherwise they print ``n/a``.

Modes: ``diffkfc`` (transition guidance on, the paper's "w/ TG"), ``diffkfc-notg``
("w/o TG"), ``inpaint`` and ``grad`` (the same network with its keyframe input dropped,
keyframes imposed by inpainting / reconstruction guidance, as MDM-inp / MDM-grad).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from . import motion as M
from .evaluator import BUILTIN_NOTE, NO_EVALUATOR_NOTE, builtin_evaluator, evaluator_metrics, load_evaluator, to_numpy
from .table import MetricTable

__all__ = ["EvalConfig", "evaluate", "sample_features",
           "mode_settings", "MODE_LABELS", "COLUMNS"]

MODE_LABELS = {
    "diffkfc": "DiffKFC (w/ TG)",
    "diffkfc-notg": "DiffKFC (w/o TG)",
    "inpaint": "inpaint (MDM-inp)",
    "grad": "grad (MDM-grad)",
    "none": "no keyframes",
}
REAL = "Real"
COLUMNS = ("fid", "rp3", "diversity", "ade", "kerr", "kerr_pose", "ks", "skate", "div_joints")


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """What ``diffkfc eval`` runs (see ``diffkfc eval --help``)."""

    checkpoint: str
    data: str
    split: str = "test"
    num_samples: int | None = None
    rate: float = 0.05
    keyframe_mode: str = "random"
    modes: tuple[str, ...] = ("diffkfc", "inpaint", "grad")
    sampler: str = "ddim"
    steps: int | None = 50
    eta: float = 0.0
    repeats: int = 1
    samples_per_motion: int = 1
    batch_size: int = 32
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    use_ema: bool = True
    evaluator: str | None = "auto"
    unit_scale: float | None = None
    diversity_pairs: int = 300
    out: str | None = None
    json: str | None = None
    extra_settings: dict = field(default_factory=dict)
    placed: bool = True
    crops: int | None = None

    def __post_init__(self) -> None:
        bad = [m for m in self.modes if m not in MODE_LABELS]
        if bad or not self.modes:
            raise ValueError(f"--modes must be a comma list of {sorted(MODE_LABELS)}, got {','.join(self.modes)!r}")
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"--modes lists a mode twice: {','.join(self.modes)!r}")
        for name in ("repeats", "samples_per_motion", "batch_size", "diversity_pairs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.num_samples is not None and self.num_samples < 1:
            raise ValueError(f"--num-samples must be >= 1, got {self.num_samples}")
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"--rate must be in [0, 1], got {self.rate}")
        if self.precision not in ("auto", "bf16-true", "bf16", "fp32"):
            raise ValueError(f"--precision must be auto, bf16-true, bf16 or fp32, got {self.precision!r}")
        if self.crops is not None and self.crops < 1:
            raise ValueError(f"--crops must be >= 1, got {self.crops}")
        if self.unit_scale is not None and not self.unit_scale > 0:
            raise ValueError(f"--unit-scale must be > 0, got {self.unit_scale}")


def mode_settings(mode: str, cfg: EvalConfig):
    """The ``SampleSettings`` of a mode."""
    from diffkfc.sampling import SampleSettings

    kw: dict[str, Any] = dict(sampler=cfg.sampler, steps=cfg.steps, eta=cfg.eta, **cfg.extra_settings)
    if mode in ("diffkfc", "none"):
        kw["mode"] = "diffkfc"
    elif mode == "diffkfc-notg":
        kw.update(mode="diffkfc", tg_mode="off")
    else:
        kw["mode"] = mode
    return SampleSettings(**kw)


def sample_features(sampler, texts: list[str], lengths: list[int], keyframes, settings, seeds: list[int],
                    *, mean=None, std=None) -> torch.Tensor:
    """The one call into :mod:`diffkfc.sampling`: un-normalised features ``[B, N, F]`` (CPU, float32)."""
    try:
        import diffkfc.sampling  # noqa: F401
    except ModuleNotFoundError as exc:  # pragma: no cover - the module exists in this tree
        raise ModuleNotFoundError(f"diffkfc eval needs diffkfc.sampling (Sampler.sample), which is missing: {exc}")
    res = sampler.sample(texts, lengths, keyframes=keyframes, settings=settings, seeds=seeds)
    raw = res.features_raw
    if raw is None:
        if mean is None or std is None:
            raise ValueError("the sampler has no dataset statistics (mean/std) to de-normalise its output")
        raw = res.features * torch.as_tensor(std, dtype=res.features.dtype, device=res.features.device) \
            + torch.as_tensor(mean, dtype=res.features.dtype, device=res.features.device)
        raw = raw * res.pad_mask[..., None]
    return raw.detach().to("cpu", torch.float32)


def _device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def load_sampler(cfg: EvalConfig):
    """``Sampler.from_checkpoint`` (``diffkfc.model.checkpoint.load_checkpoint`` + text encoder)."""
    from diffkfc.sampling import Sampler

    return Sampler.from_checkpoint(cfg.checkpoint, device=_device(cfg.device), use_ema=cfg.use_ema,
                                   precision=cfg.precision)


# ----------------------------------------------------------------------------- evaluation


class _Acc:
    """Per-motion metric values of one method over one repeat."""

    def __init__(self) -> None:
        self.values: dict[str, list[np.ndarray]] = {}
        self.desc: list[np.ndarray] = []
        self.emb: list[np.ndarray] = []

    def add(self, key: str, per_motion: np.ndarray) -> None:
        self.values.setdefault(key, []).append(np.asarray(per_motion, dtype=np.float64))

    def means(self) -> dict[str, float]:
        out = {}
        for k, parts in self.values.items():
            v = np.concatenate(parts)
            v = v[np.isfinite(v)]
            out[k] = float(v.mean()) if v.size else float("nan")
        return out


def _foot_joints(skel) -> list[int]:
    """The last foot joint of each side (t2m: toes 10, 11, as GMD)."""
    feet = list(skel.feet)
    h = len(feet) // 2
    return [feet[h - 1], feet[-1]] if h >= 1 else feet


def evaluate(cfg: EvalConfig, *, sampler=None, dataset=None, evaluator=None,
             log: Callable[[str], None] | None = None) -> MetricTable:
    """Run the evaluation of ``cfg``; returns the table (also written to ``cfg.out`` / ``cfg.json``).

    ``sampler`` (a ``diffkfc.sampling.Sampler``), ``dataset`` (a ``MotionDataset`` with
    ``normalize=False``) and ``evaluator`` (:class:`~diffkfc.metrics.evaluator.Evaluator`)
    may be given instead of being loaded from ``cfg``.
    """
    from diffkfc.data import (MotionDataset, collate_motions, features_to_placement, features_to_positions, get_skeleton,
                              sample_keyframes)
    from diffkfc.model.keyframes import Keyframes

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if sampler is None:
        sampler = load_sampler(cfg)
    if dataset is None:
        kw = {} if getattr(sampler, "max_length", None) is None else {"max_length": int(sampler.max_length)}
        if cfg.crops:  # random crops of every length (a held-out set smaller than the R-Precision batch)
            kw.update(crop="uniform")
        dataset = MotionDataset(cfg.data, cfg.split, normalize=False, random_crop=bool(cfg.crops), seed=cfg.seed, **kw)
    if getattr(dataset, "normalize", False):
        raise ValueError("dataset must be a MotionDataset with normalize=False (raw features)")
    builtin = False
    if evaluator is None and cfg.evaluator not in (None, "none"):
        if cfg.evaluator == "auto":
            evaluator = builtin_evaluator(dataset.skeleton.name, int(dataset.feature_dim))
            builtin = evaluator is not None
        else:
            evaluator = load_evaluator(cfg.evaluator)
            builtin = cfg.evaluator == "builtin"
    skel = dataset.skeleton
    if sampler.skeleton and get_skeleton(sampler.skeleton).name != skel.name:
        raise ValueError(f"--checkpoint is for skeleton {sampler.skeleton!r} but --data {cfg.data} is {skel.name!r}")
    if int(dataset.feature_dim) != int(sampler.feature_dim):
        raise ValueError(f"--data features have size {dataset.feature_dim}, the checkpoint's model {sampler.feature_dim}")
    mean = sampler.mean if sampler.mean is not None else torch.as_tensor(dataset.mean, dtype=torch.float32)
    std = sampler.std if sampler.std is not None else torch.as_tensor(dataset.std, dtype=torch.float32)
    scale = cfg.unit_scale if cfg.unit_scale is not None else (0.001 if skel.name == "kit" else 1.0)
    fps = float(getattr(dataset, "fps", skel.fps))
    feet = _foot_joints(skel)

    n_all = len(dataset)
    if cfg.crops:
        order = np.random.default_rng(cfg.seed).integers(0, n_all, cfg.crops)
    elif cfg.num_samples:
        order = np.random.default_rng(cfg.seed).permutation(n_all)[: cfg.num_samples]
    else:
        order = np.arange(n_all)
    items = [dataset[int(i)] for i in order]
    batches = [items[i:i + cfg.batch_size] for i in range(0, len(items), cfg.batch_size)]
    settings = {m: mode_settings(m, cfg) for m in cfg.modes}
    device = sampler.device

    def joints(feats: torch.Tensor) -> np.ndarray:
        return features_to_positions(feats.float(), skel).double().numpy() * scale

    def pose_only(j: np.ndarray) -> np.ndarray:
        """Joints minus the root's ground position (x, z): K-Err of the pose, not the placement."""
        ground = j[..., :1, :].copy()
        ground[..., 1] = 0.0
        return j - ground

    # ground truth, once
    gt = []
    for bi, its in enumerate(batches):
        mb = collate_motions(its)
        g = {"raw": mb.features, "lengths": mb.lengths, "texts": list(mb.texts), "joints": joints(mb.features),
             "offset": bi * cfg.batch_size}
        if evaluator is not None:
            g["text_emb"] = to_numpy(evaluator.encode_text(g["texts"]))
            g["gt_emb"] = to_numpy(evaluator.encode_motion(mb.features, mb.lengths))
        gt.append(g)

    table = MetricTable(COLUMNS, title=f"diffkfc eval: {Path(cfg.checkpoint).name} on {Path(cfg.data).name}/{cfg.split}")
    for rep in range(cfg.repeats):
        kf_gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + rep)
        div_seed = cfg.seed * 1_000_003 + rep
        real, accs = _Acc(), {m: _Acc() for m in cfg.modes}
        for g in gt:
            lengths = g["lengths"]
            kf = sample_keyframes(lengths, rate=cfg.rate, mode=cfg.keyframe_mode, generator=kf_gen,
                                  n_frames=g["raw"].shape[1], min_count=1 if cfg.rate > 0 else 0)
            g["kf"] = kf.numpy()
            if cfg.rate > 0:
                real.add("ks", M.keyframe_smoothness(g["joints"], g["kf"], lengths, fps=fps, reduce=False))
            real.add("skate", M.foot_skating_ratio(g["joints"], feet, fps, lengths=lengths, reduce=False))
            real.desc.append(M.motion_descriptor(g["joints"], lengths))
            values = (g["raw"] - mean) / std * _pad(lengths, g["raw"].shape[1])[..., None]
            keys = Keyframes(mask=kf, values=values.float())
            if cfg.placed:  # where each keyframe puts the body, in the clip's canonical frame
                keys = keys.with_placement(features_to_placement(g["raw"].float(), skel))
            g["keyframes"] = keys.to(device) if cfg.rate > 0 else None
        for mode in cfg.modes:
            t0 = time.perf_counter()
            acc = accs[mode]
            for g in gt:
                lengths = g["lengths"]
                lens = [int(n) for n in lengths.tolist()]
                samples, raw0 = [], None
                for s in range(cfg.samples_per_motion):
                    base = cfg.seed * 1_000_003 + rep * 10_007 + s * 1_000_000_007 + g["offset"]
                    keys = None if mode == "none" else g["keyframes"]
                    st = settings[mode] if keys is not None else settings[mode].replace(mode="diffkfc")
                    raw = sample_features(sampler, g["texts"], lens, keys, st,
                                          [base + i for i in range(len(lens))], mean=mean, std=std)
                    raw0 = raw if raw0 is None else raw0
                    samples.append(joints(raw))
                pred = np.stack(samples)  # [S, B, N, J, 3]
                acc.add("ade", M.ade(pred, g["joints"], g["kf"], lengths, reduce=False))
                if cfg.rate > 0:
                    acc.add("kerr", M.keyframe_error(pred, g["joints"], g["kf"], lengths, reduce=False))
                    acc.add("kerr_pose", M.keyframe_error(pose_only(pred), pose_only(g["joints"]), g["kf"], lengths,
                                                          reduce=False))
                    acc.add("ks", M.keyframe_smoothness(pred, g["kf"], lengths, fps=fps, reduce=False))
                acc.add("skate", M.foot_skating_ratio(pred[0], feet, fps, lengths=lengths, reduce=False))
                acc.desc.append(M.motion_descriptor(pred[0], lengths))
                if evaluator is not None:
                    acc.emb.append(to_numpy(evaluator.encode_motion(raw0, lengths)))
            log(f"eval: repeat {rep + 1}/{cfg.repeats} {mode}: {len(items)} motions × {cfg.samples_per_motion} "
                f"in {time.perf_counter() - t0:.1f}s")
        # table rows
        text_emb = np.concatenate([g["text_emb"] for g in gt]) if evaluator is not None else None
        gt_emb = np.concatenate([g["gt_emb"] for g in gt]) if evaluator is not None else None
        row = real.means()
        row["div_joints"] = _div(real.desc, cfg, div_seed)
        if evaluator is not None:
            em = evaluator_metrics(text_emb, gt_emb, None, diversity_pairs=cfg.diversity_pairs, generator=div_seed)
            row.update(em)
        table.add(REAL, row)
        for mode in cfg.modes:
            acc = accs[mode]
            row = acc.means()
            row["div_joints"] = _div(acc.desc, cfg, div_seed)
            if evaluator is not None:
                row.update(evaluator_metrics(text_emb, np.concatenate(acc.emb), gt_emb,
                                             diversity_pairs=cfg.diversity_pairs, generator=div_seed))
            table.add(MODE_LABELS[mode], row)

    steps = cfg.steps if cfg.steps is not None else "all"
    what = f"{len(items)} random crops" if cfg.crops else f"{len(items)} motions"
    placed = "placed" if cfg.placed else "pose-only"
    table.note(f"{what} of {cfg.split}, keyframe rate {cfg.rate:g} ({cfg.keyframe_mode}, ≥ 1 per motion, {placed}), "
               f"{cfg.sampler} {steps} steps, {cfg.repeats} repeat(s)"
               + ("; mean ± 1.96·std/√n over repeats" if cfg.repeats > 1 else ""))
    table.note(f"ADE (best of {cfg.samples_per_motion} sample(s), non-keyframe frames), K-Err: mean joint L2 at the "
               "keyframes in world space, metres; K-Err (pose): the same with each frame's root ground position "
               "(x, z) subtracted. "
               f"KS: mean joint acceleration at each keyframe and its two neighbours, m/s² at {fps:g} fps "
               "(→: closer to Real is better). Skate: GMD foot-skating ratio (feet < 5 cm, > 0.5 m/s). "
               "Div (joints): Diversity of joint-space descriptors, metres (not T2M's Diversity).")
    if any(m in cfg.modes for m in ("inpaint", "grad")):
        table.note("inpaint / grad: this DiffKFC network with its keyframe input dropped; keyframes imposed by "
                   "inpainting / reconstruction-gradient guidance (MDM-inp / MDM-grad style), not MDM.")
    if evaluator is None:
        table.note(NO_EVALUATOR_NOTE)
    elif builtin:
        table.note(BUILTIN_NOTE)
    if cfg.out:
        Path(cfg.out).expanduser().write_text(table.to_markdown(), encoding="utf-8")
        log(f"eval: wrote {cfg.out}")
    if cfg.json:
        Path(cfg.json).expanduser().write_text(table.to_json(), encoding="utf-8")
        log(f"eval: wrote {cfg.json}")
    return table


def _pad(lengths: torch.Tensor, n: int) -> torch.Tensor:
    return (torch.arange(n)[None, :] < lengths[:, None]).float()


def _div(desc: Sequence[np.ndarray], cfg: EvalConfig, seed: int) -> float:
    d = np.concatenate(desc)
    if d.shape[0] < 2:
        return float("nan")
    return M.diversity(d, n_pairs=min(cfg.diversity_pairs, d.shape[0]), generator=seed)
