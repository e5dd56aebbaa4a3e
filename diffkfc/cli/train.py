"""``diffkfc train``: train DiffKFC (paper: Adam, lr 1e-4, batch 64) on a HumanML3D-format directory.

Python::

    from diffkfc.cli.train import TrainConfig, train
    ckpt = train(TrainConfig(data="data/deepmimic", preset="small", max_steps=20_000, out="runs/small"))

Command line (one process, or ``torchrun --nproc_per_node=G -m diffkfc train ...``)::

    diffkfc train --data DIR --preset small --batch-size 64 --max-steps 20000 --out runs/small
    diffkfc train ... --resume runs/small        # continue exactly from the newest checkpoint

See :mod:`diffkfc.training.loop` for the run directory, exact resume and DDP, and
:mod:`diffkfc.model.checkpoint` for the checkpoint layout.
"""
from __future__ import annotations

import argparse
import logging

from diffkfc.training import TrainConfig, train
from diffkfc.training.config import COMPILE_MODES, COMPILE_SHAPES, PRECISIONS, TEXT_ENCODERS

__all__ = ["TrainConfig", "train", "add_arguments", "run_from_args", "config_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    g = parser.add_argument_group("run")
    g.add_argument("--data", default=None, metavar="DIR",
                   help="HumanML3D-format data set directory (default: the --resume run's, else the embedded DeepMimic clips)")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: the --resume run's, else runs/diffkfc); an existing run there "
                        "needs --resume or --overwrite")
    g.add_argument("--overwrite", action="store_true",
                   help="start anew in an existing run directory (deletes its checkpoints and log.jsonl)")
    g.add_argument("--resume", default=None, metavar="DIR",
                   help="continue exactly from a checkpoint directory, or a run directory's newest checkpoint "
                        "(the run continues in that run directory)")
    g.add_argument("--preset", default=None, choices=["paper", "small", "tiny"],
                   help="model size (default: the resumed run's; small on the embedded data, paper otherwise)")
    g.add_argument("--text-encoder", default=None, choices=TEXT_ENCODERS,
                   help="frozen text encoder (default: the preset's, minilm for paper/small); embeddings come from "
                        "<data>/text_cache.safetensors, built on first use")
    g.add_argument("--text-encoder-path", default=None, metavar="DIR", help="local weights (required for clip)")
    g.add_argument("--split", default=None, help=f"data split (default: {d.split})")
    g.add_argument("--device", default=None, help="cpu | cuda (default: cuda:LOCAL_RANK when available)")
    g.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="auto = bf16 autocast on CUDA, fp32 on CPU (default: auto)")
    g.add_argument("--compile", nargs="?", const="inductor", default="", metavar="BACKEND",
                   help="torch.compile the training loss: network, forward process and kinematic losses "
                        "(default backend: inductor); use with "
                        "--length-bucket 32 (the first padded length compiles its own graph, the others share one)")
    g.add_argument("--compile-mode", default=d.compile_mode, choices=[m for m in COMPILE_MODES if m],
                   help="torch.compile mode with --compile (reduce-overhead: CUDA graphs per shape, use with "
                        "--length-bucket; paper preset, batch 64, one H200: 20.3 ms per step against 30.0 "
                        "without, benchmarks/RESULTS.md)")
    g.add_argument("--compile-shapes", default=d.compile_shapes, choices=COMPILE_SHAPES,
                   help="with --compile: auto (the default: with --length-bucket the first padded length static, "
                        "one dynamic-length graph for the rest), static (a graph per padded length, ~100 s of "
                        "compile each for the paper preset, cached on disk; faster steps) or dynamic")
    g.add_argument("--compile-workers", type=int, default=d.compile_workers, metavar="W",
                   help="with --compile-shapes static: W processes first compile the padded lengths side by side "
                        "into Inductor's on-disk cache, which the run then reads (one process only; default: one per "
                        "padded length up to half the CPU cores, none below 2; 0 = each length compiled when it "
                        "first comes)")
    g.add_argument("--step-graphs", action="store_true", default=False,
                   help="record the whole step (loss, backward, clipping, Adam) as one CUDA graph per batch shape "
                        "and replay it: the host costs a few launches per step (CUDA, one process; with "
                        "--compile in its default mode and --length-bucket)")
    g.add_argument("--length-bucket", type=int, default=None, metavar="FRAMES",
                   help="pad each batch so that its frames + the decoder's 2 condition tokens are a multiple of "
                        "this (32: 126 frames, 128 tokens; few shapes for --compile; 0 = the batch's longest "
                        "motion, the default)")
    g.add_argument("--group-by-length", type=int, default=None, metavar="G",
                   help="batches of similar length: each run of G batches of the shuffled epoch sorted by length, "
                        "so batches are padded less (e.g. 50; 0 = random batches, the default; not with --augment "
                        "clips)")
    g.add_argument("--num-workers", type=int, default=d.num_workers, help="data-loader workers (default: 0)")
    o = parser.add_argument_group("optimisation", "with --resume, each of these not given (and --split, "
                                   "--precision, --length-bucket, --group-by-length, the logging options) is the run's")
    o.add_argument("--batch-size", type=int, default=None,
                   help=f"samples per process and step (default: {d.batch_size})")
    o.add_argument("--max-steps", type=int, default=None,
                   help="total steps (default: the resumed run's; 30000 on the embedded data, 500000 otherwise)")
    o.add_argument("--lr", type=float, default=None, help=f"Adam learning rate (default: {d.lr})")
    o.add_argument("--grad-clip", type=float, default=None, help="max gradient norm, 0 = off (default: 1.0)")
    o.add_argument("--ema-decay", type=float, default=None, help=f"EMA decay (default: {d.ema_decay})")
    o.add_argument("--no-ema-warmup", dest="ema_warmup", action="store_false", default=None,
                   help="use the EMA decay from step 0 (default: min(decay, (1+t)/(10+t)))")
    o.add_argument("--ema-every", type=int, default=None,
                   help=f"fold the weights into the EMA every N steps, with the product of their decays "
                        f"(default: {d.ema_every}; 1 = every step)")
    o.add_argument("--seed", type=int, default=None, help="run seed (default: 0)")
    o.add_argument("--keyframe-rate", type=float, default=None, help="keyframe fraction (default: 0.05)")
    o.add_argument("--keyframe-drop", type=float, default=None, help="P(no keyframes) (default: 0.1)")
    o.add_argument("--text-drop", type=float, default=None, help="P(no text) (default: 0.1)")
    o.add_argument("--placement-drop", type=float, default=None,
                   help="P(a keyframe is given without its placement, pose only) (default: 0.2)")
    o.add_argument("--augment", default=None, choices=["none", "clips"],
                   help="clips: crops of every length + speed 0.8-1.25 (default on the embedded data); none")
    o.add_argument("--kf-world-weight", type=float, default=None,
                   help="weight of the world-space keyframe loss (default: LossWeights.kf_world)")
    s = parser.add_argument_group("logging and checkpoints")
    s.add_argument("--save-every", type=int, default=None, help=f"steps between checkpoints (default: {d.save_every})")
    s.add_argument("--log-every", type=int, default=None, help=f"steps between log.jsonl lines (default: {d.log_every})")
    s.add_argument("--keep-last", type=int, default=None, help="keep the newest N checkpoints, 0 = all (default: 0)")


# Settings a resumed run goes on with when the command line does not give them (so that
# `diffkfc train --resume RUN` continues RUN as it was trained, not with the defaults).
RUN_SETTINGS = ("split", "precision", "length_bucket", "group_by_length", "batch_size", "lr", "grad_clip",
                "ema_decay", "ema_warmup", "ema_every", "seed", "keyframe_rate", "keyframe_drop", "text_drop",
                "placement_drop", "save_every", "log_every", "keep_last", "loss_weights")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's :class:`TrainConfig`: what the command line gives; with ``--resume``, the
    resumed run's value of each :data:`RUN_SETTINGS` entry not given; else the defaults."""
    given = dict(
        split=args.split, precision=args.precision, length_bucket=args.length_bucket,
        group_by_length=args.group_by_length, batch_size=args.batch_size,
        lr=args.lr, grad_clip=args.grad_clip, ema_decay=args.ema_decay, ema_warmup=args.ema_warmup,
        ema_every=args.ema_every, seed=args.seed,
        keyframe_rate=args.keyframe_rate, keyframe_drop=args.keyframe_drop, text_drop=args.text_drop,
        placement_drop=args.placement_drop, save_every=args.save_every, log_every=args.log_every,
        keep_last=args.keep_last,
        loss_weights=None if args.kf_world_weight is None else {"kf_world": args.kf_world_weight},
    )
    given = {k: v for k, v in given.items() if v is not None}
    if args.resume is not None:
        from diffkfc.model.checkpoint import read_config, resolve_checkpoint

        try:
            run = read_config(resolve_checkpoint(args.resume, what="--resume")).get("train") or {}
        except FileNotFoundError:  # train() reports it, with where it looked
            run = {}
        for name in RUN_SETTINGS:
            if name not in given and run.get(name) is not None:
                given[name] = run[name]
        if run and "ema_every" not in given and "ema_every" not in run:
            given["ema_every"] = 1  # a run from before ema_every folded every step
    return TrainConfig(
        data=args.data, out=args.out, resume=args.resume, overwrite=args.overwrite, preset=args.preset,
        text_encoder=args.text_encoder, text_encoder_path=args.text_encoder_path, device=args.device,
        num_workers=args.num_workers, max_steps=args.max_steps, augment=args.augment, compile=args.compile,
        compile_mode=args.compile_mode, compile_shapes=args.compile_shapes,
        compile_workers=args.compile_workers, step_graphs=args.step_graphs, **given,
    )


def run_from_args(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    path = train(config_from_args(args))
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        print(path)
    return 0
