"""The ``diffkfc`` command (also ``python -m diffkfc``): one module per verb.

Each verb's module (``diffkfc.cli.<verb>``) exposes ``add_arguments(parser)`` and
``run_from_args(args) -> int`` and is a thin argparse layer over the Python API. This
file only wires them: ``diffkfc --help`` lists the verbs without importing any of them
(so it stays fast), and ``diffkfc VERB ...`` imports that verb's module only, so a missing
optional dependency fails only its verb.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# verb -> (module, help)
SUBCOMMANDS = {
    "sample": ("diffkfc.cli.sample", "sample motions from text + keyframes (or a jobs file)"),
    "train": ("diffkfc.cli.train", "train a DiffKFC model"),
    "eval": ("diffkfc.cli.eval", "evaluate a checkpoint (Table 2 / Table 4 style)"),
    "convert": ("diffkfc.cli.convert", "prepare a dataset directory (e.g. the embedded deepmimic clips)"),
    "export": ("diffkfc.cli.export", "convert a sampled .npz to BVH / gif / mp4"),
    "bench": ("diffkfc.cli.bench", "run the benchmarks"),
    "demo": ("diffkfc.cli.demo", "sample a few motions with the shipped model and write npz/BVH/gif and the viewer page"),
    "view": ("diffkfc.cli.view", "write DIR/index.html, a browser viewer of DIR's motions (--serve to serve it)"),
}

__all__ = ["main", "build_parser", "SUBCOMMANDS"]


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser: the verbs and their one-line help (no verb module imported)."""
    from diffkfc import __version__

    parser = argparse.ArgumentParser(prog="diffkfc", description="DiffKFC: text + keyframes → human motion.",
                                     epilog="`diffkfc VERB --help` shows a verb's options.")
    parser.add_argument("--version", action="version", version=f"diffkfc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _verb_parser(name: str, mod) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"diffkfc {name}", description=SUBCOMMANDS[name][1])
    mod.add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SUBCOMMANDS:
        parser = build_parser()
        args = parser.parse_args(argv)  # --help / --version / an unknown verb exit here
        parser.print_help()
        return 0
    name = argv[0]
    try:
        mod = importlib.import_module(SUBCOMMANDS[name][0])
    except ModuleNotFoundError as exc:
        print(f"diffkfc {name}: not available in this installation ({exc})", file=sys.stderr)
        return 2
    args = _verb_parser(name, mod).parse_args(argv[1:])
    try:
        result = mod.run_from_args(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"diffkfc {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffkfc {name}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
