"""``diffkfc sample``: one motion from ``--text`` (+ ``--keyframes``), or a ``--jobs`` file.

Examples::

    diffkfc sample --text "a person walks forward" --length 120 --out out/
    diffkfc sample --text "a person jumps" --length 100 --keyframes clip.npz:0,40,80 --formats npz,bvh,gif
    diffkfc sample --text "waves both arms" --keyframes dataset:walk: --edit upper   # body-part editing
    torchrun --nproc_per_node=8 -m diffkfc sample --jobs jobs.jsonl --out out/ --sampler ddim --steps 50

Settings flags map one to one onto :class:`~diffkfc.sampling.SampleSettings`; a jobs line
may override any of them per job. Outputs: ``<id>.npz`` (features de-normalised, joints,
text, keyframe_idx, settings, seed, model id) plus the ``--formats`` asked for, and
``manifest.jsonl``.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from diffkfc.sampling.settings import MODES, SAMPLERS, TG_MODES, SampleSettings

__all__ = ["add_arguments", "run_from_args", "default_checkpoint", "settings_from_args", "load_sampler"]


def default_checkpoint() -> Path:
    """The shipped model: ``diffkfc/assets/pretrained/``."""
    return Path(__file__).resolve().parent.parent / "assets" / "pretrained"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SampleSettings()
    what = parser.add_argument_group("what to sample")
    what.add_argument("--text", help="description of the motion (single-motion mode)")
    what.add_argument("--length", type=int, help="frames (default: the reference motion's, else 120)")
    what.add_argument("--keyframes", metavar="SRC:FRAMES",
                      help="reference motion and frame indices: clip.npz:0,40,80 | file.bvh:10,50 | dataset:<name>:0,40 "
                           "(FRAMES may be empty with --rate)")
    what.add_argument("--rate", type=float, help="take evenly spaced keyframes at this rate (e.g. 0.05) instead of FRAMES")
    what.add_argument("--edit", choices=("upper", "lower"),
                      help="body-part editing: regenerate this part, keep the other from the --keyframes reference "
                           "on every frame")
    what.add_argument("--id", default="sample", help="output file stem in single-motion mode (default: sample)")
    what.add_argument("--jobs", metavar="JOBS.jsonl", help="batch mode: one JSON job per line (see diffkfc.sampling.jobs)")
    g = parser.add_argument_group("sampler and guidance")
    g.add_argument("--sampler", choices=SAMPLERS, default=d.sampler, help=f"default {d.sampler}")
    g.add_argument("--steps", type=int, help="denoising steps (default: all 1000 for ddpm, 50 for ddim)")
    g.add_argument("--eta", type=float, default=d.eta, help="DDIM eta (default 0)")
    g.add_argument("--mode", choices=MODES, default=d.mode,
                   help="diffkfc (model sees keyframes), inpaint (MDM-inp), grad (MDM-grad)")
    g.add_argument("--kf-scale", type=float, default=d.kf_scale, help=f"keyframe CFG scale s (default {d.kf_scale}; 1 = off)")
    g.add_argument("--text-scale", type=float, default=d.text_scale, help="text CFG scale (default 1 = off)")
    g.add_argument("--tg-scale", type=float, default=d.tg_scale, help=f"transition guidance r (default {d.tg_scale}; 0 = off)")
    g.add_argument("--tg-mode", choices=TG_MODES, default=d.tg_mode, help="x0 (default), exact (backprop), off")
    g.add_argument("--tg-steps", type=int, help="transition guidance on the last K steps only (default: all)")
    g.add_argument("--half-window", type=int, default=d.half_window, help=f"Eq. 4 half window l (default {d.half_window})")
    g.add_argument("--n-basis", type=int, default=d.n_basis, help=f"Eq. 4 DCT bases m (default {d.n_basis})")
    g.add_argument("--grad-scale", type=float, default=d.grad_scale, help="MDM-grad scale (mode grad)")
    g.add_argument("--paste-keyframes", action="store_true", help="write the given keyframes into the output")
    w = parser.add_argument_group("world-space keyframe guidance (placed keyframes: --keyframes from a motion)")
    w.add_argument("--kf-guidance", type=float, default=d.kf_guidance,
                   help=f"fraction of the Gauss-Newton step toward the keyframes' world joints taken at each "
                        f"step (default {d.kf_guidance}; 0 = off)")
    w.add_argument("--kf-guidance-iters", type=int, default=d.kf_guidance_iters,
                   help=f"conjugate-gradient iterations per step (default {d.kf_guidance_iters})")
    w.add_argument("--kf-guidance-steps", type=int, default=d.kf_guidance_steps,
                   help="world guidance on the last K steps only (default: all)")
    w.add_argument("--kf-refine-iters", type=int, default=d.kf_refine_iters,
                   help=f"Gauss-Newton steps on the final motion (default {d.kf_refine_iters}; 0 = none)")
    w.add_argument("--kf-guidance-smooth", type=float, default=d.kf_guidance_smooth,
                   help=f"blur of the correction over time, frames (default {d.kf_guidance_smooth}; 0 = none)")
    g.add_argument("--seed", type=int, default=None,
                   help="seed (single mode; default: a random one, recorded in the npz and the manifest; jobs give "
                        "their own or derive one from their id)")
    o = parser.add_argument_group("model and output")
    o.add_argument("--checkpoint", metavar="DIR",
                   help="checkpoint directory, or a training run directory (its newest checkpoint); "
                        "default: the shipped model")
    o.add_argument("--max-length", type=int, default=None, metavar="FRAMES",
                   help="accept motions up to this many frames (default: the longest the model was trained on)")
    o.add_argument("--device", default="auto", help="cpu, cuda, cuda:1, ... (auto: cuda:$LOCAL_RANK if available)")
    o.add_argument("--precision", choices=("auto", "bf16-true", "bf16", "fp32"), default="auto",
                   help="network precision: bf16-true (a bf16 copy of the weights, bf16 activations), bf16 "
                        "(autocast), fp32; x_t and the scheduler stay fp32 (default auto: bf16-true on CUDA, "
                        "fp32 on CPU)")
    o.add_argument("--cuda-graph", choices=("auto", "on", "off"), default="auto",
                   help="record the whole sampling loop as one CUDA graph per batch shape and replay it "
                        "(auto: on CUDA, a batch shape seen a second time, as --jobs batches are; on: from the "
                        "first call; CUDA only)")
    o.add_argument("--compile", action="store_true",
                   help="run the denoiser through torch.compile (fused kernels: ~15 %% faster at batch 512 "
                        "on an H100; each new batch shape compiles first, tens of seconds)")
    o.add_argument("--out", metavar="DIR", default="samples", help="output directory (default ./samples)")
    o.add_argument("--formats", default="npz,bvh,gif",
                   help="comma list of npz,bvh,gif,mp4,html (npz always written; html: DIR/index.html, the browser viewer "
                        "over every motion in --out; default npz,bvh,gif — use npz for fast batch work)")
    o.add_argument("--batch-size", type=int, default=64, help="jobs per batch (default 64)")
    o.add_argument("--data-root", metavar="DIR", help="dataset directory for dataset:<name> keyframes")
    o.add_argument("--overwrite", action="store_true", help="re-sample jobs whose outputs exist")
    o.add_argument("--writers", default="auto", metavar="N|auto",
                   help="with --jobs: 1 = one writer thread, N > 1 = N writer processes (a gif takes seconds of CPU, "
                        "a BVH tens of ms); auto (default): processes (up to 8, a core left) for 16+ jobs with "
                        "bvh/gif/mp4 files, else one thread")
    o.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true",
                   help="no progress bars (they show only on a terminal anyway)")


def _writers(value: str, jobs_path, formats) -> int:
    """``--writers``: an int >= 1, or ``auto`` (:func:`~diffkfc.sampling.jobs.default_writers`
    for the number of lines of the jobs file)."""
    from diffkfc.sampling import jobs as J

    if str(value).strip().lower() == "auto":
        with open(jobs_path, encoding="utf-8", errors="replace") as f:
            n = sum(1 for line in f if line.strip())
        return J.default_writers(n, formats)
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--writers must be an int >= 1 or auto, got {value!r}")
    return n


def settings_from_args(args: argparse.Namespace) -> SampleSettings:
    return SampleSettings(sampler=args.sampler, steps=args.steps, eta=args.eta, mode=args.mode,
                          kf_scale=args.kf_scale, text_scale=args.text_scale, tg_scale=args.tg_scale,
                          tg_mode=args.tg_mode, tg_steps=args.tg_steps, half_window=args.half_window,
                          n_basis=args.n_basis, grad_scale=args.grad_scale, paste_keyframes=args.paste_keyframes,
                          kf_guidance=args.kf_guidance, kf_guidance_iters=args.kf_guidance_iters,
                          kf_guidance_steps=args.kf_guidance_steps, kf_refine_iters=args.kf_refine_iters,
                          kf_guidance_smooth=args.kf_guidance_smooth)


def _device(name: str) -> str:
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return f"cuda:{int(os.environ.get('LOCAL_RANK', '0')) % torch.cuda.device_count()}"
        return "cpu"
    return name


def load_sampler(checkpoint: str | None, *, device: str = "auto", max_length: int | None = None,
                 precision: str | None = None, graph: bool | None = None, compile: bool = False):
    """The :class:`~diffkfc.sampling.Sampler` of ``checkpoint`` (a checkpoint or run directory;
    default: the shipped model)."""
    from diffkfc.model.checkpoint import resolve_checkpoint
    from diffkfc.sampling.sampler import Sampler

    if max_length is not None and max_length < 1:
        raise ValueError(f"--max-length must be >= 1, got {max_length}")
    try:
        ckpt = resolve_checkpoint(checkpoint or default_checkpoint(), what="--checkpoint")
    except FileNotFoundError as exc:
        hint = "" if checkpoint else " (the shipped model is not installed; train one with `diffkfc train` and pass --checkpoint)"
        raise FileNotFoundError(f"{exc}{hint}") from None
    sampler = Sampler.from_checkpoint(ckpt, device=_device(device), max_length=max_length, precision=precision,
                                      graph=graph, compile=bool(compile))
    if graph:
        from diffkfc.sampling.sampler import resolve_graph

        try:
            resolve_graph(True, sampler.device)
        except ValueError as exc:
            raise ValueError(f"--cuda-graph on: {exc}") from None
    return sampler


def _load_sampler(args):
    graph = {"on": True, "off": False}.get(getattr(args, "cuda_graph", "auto"))
    return load_sampler(args.checkpoint, device=args.device, max_length=args.max_length,
                        precision=getattr(args, "precision", None), graph=graph,
                        compile=getattr(args, "compile", False))


def run_from_args(args: argparse.Namespace) -> int:
    from diffkfc.sampling import jobs as J
    from diffkfc.sampling.references import body_part_keyframes, frames_at_rate, keyframes_from_references, load_reference, parse_keyframe_spec

    settings = settings_from_args(args)  # ValueError names the setting
    formats = J._check_formats(args.formats.split(","))
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.jobs:
        if args.text or args.keyframes:
            raise ValueError("--jobs cannot be combined with --text / --keyframes (put them in the jobs file)")
        if not Path(args.jobs).is_file():
            raise FileNotFoundError(f"--jobs: file not found: {args.jobs}")
        writers = _writers(args.writers, args.jobs, formats)
        sampler = _load_sampler(args)
        counts = J.run_jobs(sampler, args.jobs, args.out, settings=settings, formats=formats,
                            batch_size=args.batch_size, data_root=args.data_root, progress=not args.quiet,
                            overwrite=args.overwrite, writers=writers)
        print(f"diffkfc sample: {counts['ok']} ok, {counts['skipped']} skipped, {counts['error']} error(s) -> {args.out}")
        _print_page(args.out, formats)
        return 1 if counts["error"] else 0

    # single motion: validate everything before loading the model
    if args.text is None:
        raise ValueError("--text is required (or give --jobs)")
    if not args.text.strip():
        raise ValueError("--text is empty; describe the motion")
    if args.length is not None and args.length < 1:
        raise ValueError(f"--length must be >= 1, got {args.length}")
    J.validate_job_id(args.id, name="--id")
    if args.seed is None:
        import secrets

        args.seed = secrets.randbelow(2**31)
    spec = parse_keyframe_spec(args.keyframes) if args.keyframes else None
    if args.rate is not None and not 0 < args.rate <= 1:
        raise ValueError(f"--rate must lie in (0, 1], got {args.rate}")
    if spec is not None and spec.frames is None and args.rate is None and args.edit is None:
        raise ValueError("--keyframes: give frames (SRC:0,40,80) or --rate")
    if args.edit and spec is None:
        raise ValueError("--edit needs --keyframes SRC (the reference motion)")
    if spec is None and (args.mode != "diffkfc"):
        raise ValueError(f"--mode {args.mode} needs --keyframes")
    if spec is not None and spec.kind in ("npz", "bvh") and not Path(spec.source).is_file():
        raise FileNotFoundError(f"--keyframes: file not found: {spec.source}")
    sampler = _load_sampler(args)
    if args.length is not None and args.length > sampler.max_length:
        raise ValueError(f"--length {args.length} exceeds the model's maximum of {sampler.max_length} frames "
                         "(the longest motion it was trained on); raise it deliberately with --max-length")
    ref = frames = None
    if spec is not None:
        ref = load_reference(spec, skeleton=sampler.skeleton, mean=sampler.mean, std=sampler.std,
                             data_root=args.data_root, feature_dim=sampler.feature_dim)
    length = args.length or (min(ref.length, sampler.max_length or ref.length) if ref is not None else 120)
    if args.edit:
        import torch

        if length > ref.length:
            raise ValueError(f"--length {length} is longer than the reference motion ({ref.length} frames)")
        feats = torch.from_numpy(ref.features[:length].copy())[None]
        keep = "lower" if args.edit == "upper" else "upper"
        kf = body_part_keyframes(feats, [length], sampler.skeleton, keep=keep).to(sampler.device)
        frames = list(range(length))
        return _single_direct(sampler, args, settings, formats, kf, frames, length)
    if ref is not None:
        frames = spec.frames or frames_at_rate(min(length, ref.length), args.rate)
        keyframes_from_references([ref], [frames], [length], feature_dim=sampler.feature_dim)  # validate
    job = J.Job(line=1, id=args.id, text=args.text, length=length, seed=args.seed, keyframes=spec, rate=args.rate)
    if not Path(args.out).exists():
        Path(args.out).mkdir(parents=True)
    counts = J.run_jobs(sampler, [job], args.out, settings=settings, formats=formats, rank=0, world=1,
                        data_root=args.data_root, progress=not args.quiet, overwrite=True)
    rec = J.read_manifest(args.out)[-1]
    if counts["error"]:
        raise ValueError(rec["message"])
    print("diffkfc sample: wrote " + ", ".join(str(Path(args.out) / f) for f in rec["files"]) + f" (seed {args.seed})")
    _print_page(args.out, formats)
    return 0


def _print_page(out, formats) -> None:
    """Print the viewer page's path where ``html`` was asked for (run_jobs wrote it)."""
    page = Path(out) / "index.html"
    if "html" in formats and page.is_file():
        print(f"diffkfc sample: viewer {page}")


def _single_direct(sampler, args, settings, formats, kf, frames, length) -> int:
    """Body-part editing: a per-feature keyframe mask, sampled and written directly."""
    from diffkfc.sampling import jobs as J

    res = sampler.sample([args.text], [length], keyframes=kf, settings=settings, seeds=[args.seed])
    feats = (res.features_raw if res.features_raw is not None else res.features)[0, :length].float().cpu()
    job = J.Job(line=1, id=args.id, text=args.text, length=length, seed=args.seed)
    st = settings
    files = J._write_outputs(sampler, job, st, {"features": feats, "keyframe_idx": []}, Path(args.out), formats, {})
    print("diffkfc sample: wrote " + ", ".join(map(str, files)))
    if "html" in formats:
        from diffkfc.viewer import write_viewer

        print(f"diffkfc sample: viewer {write_viewer(args.out)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m diffkfc.cli.sample`` (what ``diffkfc sample`` runs; handy under torchrun)."""
    import sys

    parser = argparse.ArgumentParser(prog="diffkfc sample")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_from_args(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"diffkfc sample: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
