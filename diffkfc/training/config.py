"""``TrainConfig``: every setting of a training run, saved beside each checkpoint."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

__all__ = ["TrainConfig", "PRECISIONS", "TEXT_ENCODERS"]

PRECISIONS = ("auto", "bf16", "fp32")
COMPILE_MODES = ("", "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
#: How ``compile`` treats the padded lengths (:attr:`TrainConfig.compile_shapes`).
COMPILE_SHAPES = ("auto", "static", "dynamic")
TEXT_ENCODERS = ("minilm", "clip", "hash")


DEFAULT_OUT = "runs/diffkfc"
AUGMENTS: dict[str, dict[str, Any]] = {"none": {}, "clips": {"crop": "uniform", "speed": (0.8, 1.25)}}
EMBEDDED_MAX_STEPS = 30_000


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """A training run (paper defaults: Adam, lr 1e-4, batch 64, 500K steps).

    Attributes:
        data: HumanML3D-format data set directory; ``None`` = the resumed run's, else the
            embedded DeepMimic clips (:func:`diffkfc.data.ensure_deepmimic`).
        out: run directory (``log.jsonl``, ``checkpoints/step-XXXXXXXX/``); ``None`` = the
            run directory of ``resume``, else ``runs/diffkfc``. An existing non-empty run
            directory is an error unless ``resume`` or ``overwrite`` is set.
        preset: model preset (``paper``, ``small``, ``tiny``); ``None`` = the resumed run's,
            else ``small`` on the embedded data (``data=None``, ~40 clips) and ``paper`` otherwise.
        batch_size: samples per process and step (global batch = ``batch_size · world``).
        max_steps: total optimiser steps (a resumed run continues up to this); ``None`` = the
            resumed run's, else 30,000 on the embedded data and 500,000 otherwise.
        overwrite: allow training into an existing run directory without ``resume`` (its
            checkpoints and log are deleted first).
        lr: Adam learning rate (constant, as in the paper).
        ema_decay: EMA decay; ``ema_warmup`` uses ``min(decay, (1+t)/(10+t))``.
        ema_every: fold the weights into the EMA every this many steps, with the product of
            their decays (:class:`~diffkfc.training.ema.EMA`; ``1`` = every step).
        grad_clip: max global gradient norm (``0`` = no clipping).
        seed: run seed; every step's randomness is derived from ``(seed, step, rank)``.
        save_every: checkpoint every this many steps (and always at the end).
        log_every: one ``log.jsonl`` line (means over the interval) every this many steps.
        keep_last: keep only the newest this many checkpoints (``0`` = keep all).
        text_encoder: ``minilm``, ``clip`` or ``hash``; ``None`` = the preset's.
        text_encoder_path: local weights for ``clip``.
        split: data split to train on.
        keyframe_rate / keyframe_drop / text_drop: paper §Implementation (5 %, 10 %, 10 %).
        num_workers: data-loader workers (results do not depend on it).
        precision: ``auto`` (bf16 autocast on CUDA, fp32 on CPU), ``bf16`` or ``fp32``.
        device: ``None``/``"auto"``, ``"cpu"``, ``"cuda"``.
        resume: a checkpoint directory, or a run directory (its newest checkpoint).
        model_overrides: :class:`~diffkfc.model.ModelConfig` fields to override.
        loss_weights: :class:`~diffkfc.training.losses.LossWeights` fields to override.
        dataset_kwargs: extra keyword arguments for ``MotionDataset``.
        augment: ``MotionDataset`` augmentation: ``"none"``, or ``"clips"`` — crops of
            every length and speed factors 0.8–1.25 (``crop="uniform"``,
            ``speed=(0.8, 1.25)``), for a few long clips; ``None`` = ``"clips"`` on the
            embedded data, ``"none"`` otherwise (HumanML3D's own crops). Mirroring is part
            of the embedded data (mirrored copies with mirrored captions).
        placement_drop: probability that a training keyframe is given without its
            placement (pose only), for models with placed keyframes.
        compile: ``torch.compile`` the training loss — network, forward process and
            kinematic losses, forward and backward (``losses.compile_loss``; under DDP
            the DDP module) — (``""`` = eager; else the backend, e.g. ``"inductor"``). Use it with
            ``length_bucket``: the first padded length compiles a graph of its own, the
            second one graph with a dynamic length that every later length reuses (the
            global DMA block passes the constant ``ops.GLOBAL_SPAN``). Checkpoints hold the bare network's weights either way.
        compile_shapes: how ``compile`` treats the padded lengths: ``"auto"`` (the default:
            as above with ``length_bucket``, else one dynamic graph), ``"static"`` (a graph of
            its own per padded length, each compiled when its length first comes: ~100 s
            each for the ``paper`` preset on a 16-core host, cached on disk for later runs;
            kernels that know their sizes, faster per step) or ``"dynamic"`` (one graph for
            every length). Use ``"static"`` with ``length_bucket``.
        compile_workers: with ``compile_shapes="static"``, ``W > 0`` processes first compile
            the run's padded lengths side by side (a share each, one step per length) into
            Inductor's on-disk cache, which the run then reads back (:mod:`.precompile`):
            the compiles of ``W`` lengths in the time of about one. One process only (not
            under ``torchrun``); ``0`` = each length compiled when it first comes; ``None``
            (the default) = :func:`.precompile.auto_workers`: with static shapes and Inductor
            in one process, one per padded length up to half the CPU cores (none below two).
        compile_mode: ``torch.compile``'s ``mode`` with ``compile`` (``""`` = its default;
            ``"reduce-overhead"`` records CUDA graphs per shape: use with
            ``length_bucket``).
        length_bucket: pad every batch so that its frames plus the decoder's two condition
            tokens are a multiple of this many (at most the data's ``max_length`` frames):
            batches share a few shapes (compiled kernels and CUDA graphs are per shape), and
            with 32 a batch of 97-126 frames gives the decoder 128 tokens, one attention tile
            (cuDNN's forward + backward with the key mask and dropout: 0.128 ms at 128 tokens,
            0.233 at 130 on an H100); ``0`` = pad to the longest motion of the batch.
            Padding frames are masked out of the model and the loss.
        group_by_length: ``0`` = batches drawn at random (the default); ``G > 0`` = each run
            of ``G`` global batches of the epoch's shuffled order sorted by length, so a batch
            holds motions of similar length and is padded less (``ShardedBatches``; the
            samples of an epoch and the exact resume are unchanged). Needs lengths known
            before a sample is drawn: not with ``augment="clips"`` (crops of random length).
        step_graphs: record the whole step after the draws — loss, backward, clipping and
            Adam — as one CUDA graph per batch shape and replay it (:mod:`.graphs`): the host
            then costs a few launches per step. CUDA and one process only; with ``compile``
            in its default mode (not ``reduce-overhead``). Use with ``length_bucket`` (a
            graph per padded length).
    """

    data: str | None = None
    out: str | None = None
    preset: str | None = None
    batch_size: int = 64
    max_steps: int | None = None
    lr: float = 1e-4
    ema_decay: float = 0.9999
    ema_warmup: bool = True
    ema_every: int = 10
    grad_clip: float = 1.0
    seed: int = 0
    save_every: int = 10_000
    log_every: int = 100
    keep_last: int = 0
    text_encoder: str | None = None
    text_encoder_path: str | None = None
    split: str = "train"
    keyframe_rate: float = 0.05
    keyframe_drop: float = 0.1
    text_drop: float = 0.1
    num_workers: int = 0
    precision: str = "auto"
    device: str | None = None
    resume: str | None = None
    overwrite: bool = False
    model_overrides: Mapping[str, Any] = field(default_factory=dict)
    loss_weights: Mapping[str, Any] = field(default_factory=dict)
    dataset_kwargs: Mapping[str, Any] = field(default_factory=dict)
    augment: str | None = None
    placement_drop: float = 0.2
    compile: str = ""
    compile_mode: str = ""
    compile_shapes: str = "auto"
    compile_workers: int | None = None
    length_bucket: int = 0
    group_by_length: int = 0
    step_graphs: bool = False

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_steps", "save_every", "log_every"):
            v = getattr(self, name)
            if v is None and name == "max_steps":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name} must be a positive int, got {v!r}")
        for name in ("keep_last", "num_workers", "seed", "length_bucket", "group_by_length", "compile_workers"):
            v = getattr(self, name)
            if v is None and name == "compile_workers":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"TrainConfig.{name} must be an int >= 0, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")
        if not 0.0 <= self.ema_decay <= 1.0:
            raise ValueError(f"TrainConfig.ema_decay must lie in [0, 1], got {self.ema_decay}")
        if isinstance(self.ema_every, bool) or not isinstance(self.ema_every, int) or self.ema_every < 1:
            raise ValueError(f"TrainConfig.ema_every must be an int >= 1, got {self.ema_every!r}")
        if self.grad_clip < 0:
            raise ValueError(f"TrainConfig.grad_clip must be >= 0, got {self.grad_clip}")
        if self.augment is not None and self.augment not in AUGMENTS:
            raise ValueError(f"TrainConfig.augment must be one of {tuple(AUGMENTS)}, got {self.augment!r}")
        for name in ("keyframe_rate", "keyframe_drop", "text_drop", "placement_drop"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"TrainConfig.{name} must lie in [0, 1], got {v}")
        if not isinstance(self.compile, str):
            raise ValueError(f"TrainConfig.compile must be a torch.compile backend name or '', got {self.compile!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"TrainConfig.compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.compile_mode and not self.compile:
            raise ValueError("TrainConfig.compile_mode needs compile (a torch.compile backend, e.g. 'inductor')")
        if self.compile_shapes not in COMPILE_SHAPES:
            raise ValueError(f"TrainConfig.compile_shapes must be one of {COMPILE_SHAPES}, got {self.compile_shapes!r}")
        if self.compile_shapes != "auto" and not self.compile:
            raise ValueError(f"TrainConfig.compile_shapes={self.compile_shapes!r} needs compile (a torch.compile "
                             "backend, e.g. 'inductor')")
        if self.compile_shapes == "static" and not self.length_bucket:
            raise ValueError("TrainConfig.compile_shapes='static' needs length_bucket (without it every batch length "
                             "would compile a graph of its own)")
        if self.compile_workers and self.compile_shapes != "static":
            raise ValueError(f"TrainConfig.compile_workers={self.compile_workers} needs compile_shapes='static' (a graph "
                             f"per padded length to compile ahead), got compile_shapes={self.compile_shapes!r}")
        if not isinstance(self.step_graphs, bool):
            raise ValueError(f"TrainConfig.step_graphs must be a bool, got {self.step_graphs!r}")
        if self.step_graphs and self.compile_mode in ("reduce-overhead", "max-autotune"):
            raise ValueError(f"TrainConfig.step_graphs records the whole step as one CUDA graph already; compile_mode "
                             f"{self.compile_mode!r} would record graphs inside it (use compile's default mode)")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.text_encoder is not None and self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(f"TrainConfig.text_encoder must be one of {TEXT_ENCODERS}, got {self.text_encoder!r}")
        from ..model.config import PRESETS

        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        for name in ("model_overrides", "loss_weights", "dataset_kwargs"):
            object.__setattr__(self, name, dict(getattr(self, name)))

    def resolved(self) -> "TrainConfig":
        """This config with ``out``, ``preset``, ``max_steps`` and ``augment`` made concrete
        (see the attributes); with ``resume``, what is not given (``data``, ``preset``,
        ``max_steps``, ``augment``, ``out``) is the resumed run's."""
        from ..model.checkpoint import read_config, resolve_checkpoint

        data, preset, max_steps, out, augment = self.data, self.preset, self.max_steps, self.out, self.augment
        if self.resume is not None:
            ckpt = resolve_checkpoint(self.resume, what="--resume")
            train = read_config(ckpt).get("train") or {}
            # what the run was given: a resumed run goes on with its own data set and augmentation
            if data is None and train.get("data") is not None:
                data = train["data"]
                if not Path(data).is_dir():
                    raise ValueError(f"--resume {self.resume}: the run's data set {data} is not a directory here; "
                                     "pass --data")
            preset = preset or train.get("preset")
            max_steps = max_steps or train.get("max_steps")
            augment = augment or train.get("augment")
            if out is None:
                from .loop import run_dir_of

                out = str(run_dir_of(ckpt))
        embedded = data is None
        preset = preset or ("small" if embedded else "paper")
        max_steps = max_steps or (EMBEDDED_MAX_STEPS if embedded else 500_000)
        augment = augment or ("clips" if embedded else "none")
        return dataclasses.replace(self, data=data, preset=preset, max_steps=int(max_steps), out=out or DEFAULT_OUT,
                                   augment=augment)

    def dataset_options(self) -> dict[str, Any]:
        """``MotionDataset`` keyword arguments: the augmentation's, then ``dataset_kwargs``."""
        return {**AUGMENTS[self.augment or "none"], **self.dataset_kwargs}

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (dict(v) if isinstance(v := getattr(self, f.name), Mapping) else v)
                for f in dataclasses.fields(self)}

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)
