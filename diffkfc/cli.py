"""The ``diffkfc`` command (also ``python -m diffkfc``): a thin layer over the Python API.

Subcommands: ``sample``, ``train``, ``eval``, ``convert``, ``export``, ``bench``, ``demo``.
Each lives in its module, which exposes ``add_arguments(parser)`` and
``run_from_args(args)``; this file only wires them and imports them on demand, so
``diffkfc --help`` is fast and a missing optional dependency fails only its subcommand.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, help)
SUBCOMMANDS = {
    "sample": ("diffkfc.sampling.cli_sample", "sample motions from text + keyframes (or a jobs file)"),
    "train": ("diffkfc.train", "train a DiffKFC model"),
    "eval": ("diffkfc.metrics.cli_eval", "evaluate a checkpoint (Table 2 / Table 4 style)"),
    "convert": ("diffkfc.cli_convert", "prepare a dataset directory (e.g. the embedded deepmimic clips)"),
    "export": ("diffkfc.cli_export", "convert a sampled .npz to BVH / gif / mp4"),
    "bench": ("diffkfc.cli_bench", "run the benchmarks"),
    "demo": ("diffkfc.demo", "sample a few motions with the shipped model and write npz/BVH/gif"),
}


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="diffkfc", description="DiffKFC: text + keyframes → human motion.")
    parser.add_argument("--version", action="version", version=f"diffkfc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        mod = _import(module, required=False)
        if mod is not None:
            mod.add_arguments(p)
        else:
            p.set_defaults(_missing=True)
    return parser


def _import(module: str, required: bool = True):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError:
        if required:
            raise
        return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS and not any(a in ("-h", "--help") for a in argv[:1]):
        # Build only the subcommand that runs: its import errors surface with their message.
        name = argv[0]
        module, help_text = SUBCOMMANDS[name]
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            print(f"diffkfc {name}: not available in this installation ({exc})", file=sys.stderr)
            return 2
        parser = argparse.ArgumentParser(prog=f"diffkfc {name}", description=help_text)
        mod.add_arguments(parser)
        args = parser.parse_args(argv[1:])
        try:
            result = mod.run_from_args(args)
        except (ValueError, TypeError, FileNotFoundError) as exc:
            print(f"diffkfc {name}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"diffkfc {name}: interrupted", file=sys.stderr)
            return 130
        return int(result or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    print(f"diffkfc {args.command}: not available in this installation", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
