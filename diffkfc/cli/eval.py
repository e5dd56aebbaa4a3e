"""``diffkfc eval``: the argparse layer over :func:`diffkfc.metrics.evaluate.evaluate`."""
from __future__ import annotations

import argparse

from diffkfc.metrics.evaluate import MODE_LABELS, EvalConfig, evaluate

__all__ = ["add_arguments", "config_from_args", "run_from_args"]




def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, metavar="DIR", help="checkpoint directory")
    parser.add_argument("--data", required=True, metavar="DIR", help="HumanML3D-format dataset directory")
    parser.add_argument("--split", default="test", help="split file to evaluate (default: test)")
    parser.add_argument("--num-samples", type=int, default=None, metavar="N",
                        help="evaluate N motions of the split, drawn with --seed (default: all)")
    parser.add_argument("--rate", type=float, default=0.05,
                        help="keyframe rate (default 0.05, at least 1 keyframe; 0 = no keyframes)")
    parser.add_argument("--crops", type=int, default=None, metavar="N",
                        help="evaluate N random crops of every length of the split (drawn with --seed), e.g. to "
                             "fill R-Precision's batch of 32 from a small held-out set (default: each motion once)")
    parser.add_argument("--pose-only", dest="placed", action="store_false",
                        help="keyframes without their placement (pose only); default: placed keyframes")
    parser.add_argument("--keyframe-mode", default="random", choices=("random", "uniform", "ends"))
    parser.add_argument("--modes", default="diffkfc,inpaint,grad",
                        help=f"comma list of {','.join(MODE_LABELS)} (default: diffkfc,inpaint,grad)")
    parser.add_argument("--sampler", default="ddim", choices=("ddpm", "ddim"))
    parser.add_argument("--steps", type=int, default=50, help="denoising steps (default 50; 0 = all training steps)")
    parser.add_argument("--eta", type=float, default=0.0, help="DDIM eta (default 0)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="repeat with fresh keyframes and noise; tables show mean ± 1.96·std/√n (paper: 20)")
    parser.add_argument("--samples-per-motion", type=int, default=1, metavar="S",
                        help="samples per motion; ADE takes the one closest to GT (default 1)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--precision", choices=("auto", "bf16-true", "bf16", "fp32"), default="auto",
                        help="network precision while sampling: bf16-true (bf16 weights), bf16 autocast or fp32 "
                             "(default auto: bf16-true on CUDA)")
    parser.add_argument("--ema", dest="use_ema", action=argparse.BooleanOptionalAction, default=True,
                        help="use the EMA weights when the checkpoint has them (default: yes)")
    parser.add_argument("--evaluator", default="auto", metavar="DIR",
                        help="text–motion evaluator for FID / R-Precision / Diversity: a directory, 'builtin', 't2m:DIR' / 'kit:DIR' (the official T2M evaluator's files), "
                             "'none', or 'auto' (default: the shipped contrastive evaluator on data of its "
                             "skeleton, else none → n/a)")
    parser.add_argument("--unit-scale", type=float, default=None,
                        help="multiply joints by this to get metres (default: 0.001 for kit, else 1)")
    parser.add_argument("--out", default=None, metavar="FILE", help="write the table as markdown")
    parser.add_argument("--json", default=None, metavar="FILE", help="write every run and the summary as JSON")


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    modes = tuple(m.strip() for m in str(args.modes).split(",") if m.strip())
    steps = None if args.steps in (None, 0) else int(args.steps)
    return EvalConfig(
        checkpoint=args.checkpoint, data=args.data, split=args.split, num_samples=args.num_samples, rate=args.rate,
        keyframe_mode=args.keyframe_mode, modes=modes, sampler=args.sampler, steps=steps, eta=args.eta,
        repeats=args.repeats, samples_per_motion=args.samples_per_motion, batch_size=args.batch_size, seed=args.seed,
        device=args.device, precision=args.precision, use_ema=args.use_ema, evaluator=args.evaluator, unit_scale=args.unit_scale,
        out=args.out, json=args.json, crops=args.crops, placed=args.placed)


def run_from_args(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    table = evaluate(cfg)
    print(table.to_text(), end="")
    return 0

